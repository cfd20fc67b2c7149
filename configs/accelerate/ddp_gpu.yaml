# DDP over the GPUs of one machine, bf16 autocast (resvla.train picks bf16 itself with precision=auto):
#   accelerate launch --config_file configs/accelerate/ddp_gpu.yaml -m resvla.cli train ...
# Set num_processes to the number of GPUs. batch_size in the training config is the global batch.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
use_cpu: false
num_machines: 1
machine_rank: 0
num_processes: 8
gpu_ids: all
mixed_precision: bf16
main_process_port: 29500
rdzv_backend: static
same_network: true
