# One node, 8 GPUs, data parallel (DDP), bf16 autocast over fp32 master weights.
#   accelerate launch --config_file configs/paper/accelerate_8gpu.yaml -m vidman.cli pretrain \
#       --config paper/stage1 --data DATA --vae sd-vae-ft-ema --out runs/stage1
# The global batch (--batch-size) is split over the 8 processes: 384 -> 48 per GPU (see README,
# Scale-out, for the memory per GPU and when to add --grad-accum). vidman's trainer does not
# support distributed_type FSDP (it refuses it): the paper preset fits under DDP.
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
