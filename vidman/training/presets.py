"""Named run presets: model size, image size and optimisation for each stage.

``tiny`` and ``small`` train on a 2-core CPU; ``paper`` is the paper's configuration (12-layer
STDiT, hidden 1152, 256 px, sd-vae-ft-ema, T5 captions, batch 384) and trains on GPUs. The paper's
learning rates (2e-5 stage 1, 1e-4 stage 2) are tuned for batch 384 and 100k steps; the CPU presets
use larger rates because they run a few thousand steps at batch 32, and their stage 1 uses
v-prediction of the residual from the last history frame instead of the paper's epsilon-prediction
(README, "Stage 1 against the copy-last-frame baseline": 26.2 against 20.5 dB after 1000 steps).

``token_grid`` fixes the STDiT's spatial tokens per side, so a preset's cost does not depend on the
VAE: the patch is the latent side divided by it (an 8x VAE at 64 px gives 8x8 latents and patch 2,
as Open-Sora; a 4x VAE gives 16x16 latents and patch 4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vidman.errors import InvalidInput


@dataclass
class RunPreset:
    stdit: str  # STDiT size preset (vidman.models.stdit.PRESETS)
    image_size: int  # frames are resized to this square size before the VAE
    text_encoder: str  # "minilm" (offline default), "clip" or "t5"
    stage1_lr: float  # AdamW peak LR for video pretraining
    stage1_steps: int  # optimizer steps of stage 1
    stage2_lr: float  # AdamW peak LR for the action stage
    stage2_steps: int  # optimizer steps of stage 2
    batch_size: int  # per-process batch
    warmup_steps: int = 100  # stage-2 warm-up (capped at a tenth of the run) before stage2_schedule
    stage2_schedule: str = "inverse_sqrt"  # stage-2 LR after warm-up: the paper's "inverse_sqrt", or "constant" / "cosine"
    dropout: float = 0.1  # STDiT, adapter and action-head dropout (the paper's 0.1; Open-Sora v1.0 trains with 0)
    gate_init: float = 6.0  # adapter tanh-gate init: 6 = open, as the released code (0 = Flamingo's closed gate)
    grad_accum: int = 1  # micro-batches per step
    head_hidden: int = 128  # diffusion action head width
    ema_decay: float = 0.99  # EMA horizon ~1/(1-decay) steps: short CPU runs need a short one
    prediction_type: str = "epsilon"  # stage-1 target (WorldModelConfig.prediction_type)
    residual: bool = False  # stage 1 diffuses the change from the last history frame (WorldModelConfig.residual)
    token_grid: int = 0  # spatial tokens per side; the STDiT patch is latent side // token_grid (0: the STDiT preset's patch)
    stdit_overrides: dict = field(default_factory=dict)  # e.g. {"grad_checkpointing": True}


# The CPU presets train a few thousand steps: no dropout (it slowed fitting and cost ~20% of a step;
# Open-Sora v1.0 uses none) and a constant stage-2 LR after warm-up, so the late steps of a short run
# are not starved by the paper's inverse-sqrt decay (README, "Stage 2: what makes it learn").
_CPU_STAGE2 = dict(dropout=0.0, stage2_schedule="constant")

PRESETS: dict[str, RunPreset] = {
    "tiny": RunPreset(stdit="tiny", image_size=64, text_encoder="minilm", stage1_lr=3e-4, stage1_steps=1500,
                      stage2_lr=3e-4, stage2_steps=1500, batch_size=32, head_hidden=128,
                      prediction_type="v_prediction", residual=True, token_grid=4, **_CPU_STAGE2),
    "small": RunPreset(stdit="small", image_size=128, text_encoder="minilm", stage1_lr=2e-4, stage1_steps=5000,
                       stage2_lr=2e-4, stage2_steps=5000, batch_size=32, head_hidden=256, ema_decay=0.995,
                       prediction_type="v_prediction", residual=True, token_grid=8, **_CPU_STAGE2),
    "paper": RunPreset(stdit="paper", image_size=256, text_encoder="t5", stage1_lr=2e-5, stage1_steps=100_000,
                       stage2_lr=1e-4, stage2_steps=300_000, batch_size=384, warmup_steps=1000, head_hidden=512,
                       ema_decay=0.9999, token_grid=16, stdit_overrides={"grad_checkpointing": True}),
}


def run_preset(name: str) -> RunPreset:
    if name not in PRESETS:
        raise InvalidInput(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
