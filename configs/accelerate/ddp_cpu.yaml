# DDP on CPU processes (gloo), one machine: accelerate launch --config_file THIS -m resvla.cli train ...
# accelerate only spawns several processes through its "multi-GPU" launcher (torchrun); resvla.train
# then builds its Accelerator with cpu=True when there is no CUDA, which forms a gloo group.
# Measured with torch 2.13 CPU + accelerate 1.16 (see docs/training.md).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
use_cpu: false
num_machines: 1
machine_rank: 0
num_processes: 2
mixed_precision: 'no'
main_process_ip: 127.0.0.1
main_process_port: 29500
rdzv_backend: static
same_network: true
