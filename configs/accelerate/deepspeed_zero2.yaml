# DeepSpeed ZeRO-2 + bf16, the paper's multi-GPU setting (4 GPUs, DeepSpeed, BFloat16).
# NOTE: `resvla train` refuses DeepSpeed for now (its checkpoints do not hold sharded optimizer
# state yet); train with configs/accelerate/ddp_gpu.yaml meanwhile. See docs/backbones.md.
#   pip install deepspeed
#   accelerate launch --config_file configs/accelerate/deepspeed_zero2.yaml -m resvla.cli train ...
# ZeRO-2 shards optimizer states and gradients across the GPUs; every GPU keeps the whole model.
# Under DeepSpeed, accelerate leaves gradient clipping to the engine (accelerator.clip_grad_norm_
# only reports the norm), so the clip norm lives here: keep it equal to optim.grad_clip (the
# paper: 1.0). Set num_processes to your GPU count.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 2
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
mixed_precision: bf16
num_machines: 1
num_processes: 4
machine_rank: 0
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
