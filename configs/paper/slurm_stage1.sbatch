#!/bin/bash
# The paper's stage 1 on 2 nodes x 8 GPUs (16 GPUs, as the paper's 16 V100s): torchrun on every node,
# rendezvous on the first. Re-submitting (or --requeue after a preemption) runs the same command,
# which resumes from the run directory's latest checkpoint.
#   sbatch configs/paper/slurm_stage1.sbatch DATA VAE_DIR OUT_DIR
#SBATCH --job-name=vidman-stage1
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=48:00:00
#SBATCH --requeue
#SBATCH --output=%x-%j.out
set -euo pipefail
DATA=${1:?dataset root}
VAE=${2:?diffusers sd-vae-ft-ema directory}
OUT=${3:?run directory}
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export OMP_NUM_THREADS=8
srun torchrun --nnodes "$SLURM_NNODES" --nproc_per_node 8 \
    --rdzv_id "$SLURM_JOB_ID" --rdzv_backend c10d --rdzv_endpoint "$HEAD:29500" \
    -m vidman.cli pretrain --config paper/stage1 --data "$DATA" --vae "$VAE" --out "$OUT"
