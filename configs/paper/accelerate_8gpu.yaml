# One node, 8 GPUs, data parallel (DDP), bf16 autocast over fp32 master weights.
#   accelerate launch --config_file configs/paper/accelerate_8gpu.yaml -m vidman.cli pretrain \
#       --config paper/stage1 --data DATA --vae sd-vae-ft-ema --out runs/stage1
# The global batch (--batch-size) is split over the 8 processes: 384 -> 48 per GPU (see README,
# Scale-out, for the memory per GPU and when to add --grad-accum).
# FSDP: keep this file and add --fsdp to pretrain/finetune. vidman shards the model itself with
# PyTorch's FSDP2 (one unit per STDiT block and adapter; checkpoints in the 1-process format); an
# accelerate config with distributed_type FSDP is refused (accelerate cannot run it on CPUs, where
# vidman's FSDP path is tested).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: bf16
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
downcast_bf16: 'no'
