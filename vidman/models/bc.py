"""Plain image behaviour cloning: the reference point VidMan's ablations are read against.

VidMan (Wen et al., NeurIPS 2024) argues that a video-diffusion world model gives a policy
"implicit inverse dynamics" that plain imitation lacks; its "no video pretraining" ablation
(CALVIN avg len 2.89 vs 3.42) is the paper's version of that comparison. This module is the
simplest honest baseline on the same windows: a small CNN over the same m history frames of each
camera, plus proprioception and the instruction embedding, an MLP, and one MSE-regressed action
chunk (the deterministic-regression BC of e.g. RT-1/ACT without their tokenisers or CVAE).

No pretrained vision encoder, no diffusion, no world model: whatever VidMan gains over this, it
gains from the parts this lacks. Sized to train at a useful rate on 2 CPU cores at 64 px.
``BCPolicy`` is the deployable policy (``vidman.models.policy.Policy``), served and evaluated
exactly as VidMan's; its training is ``vidman.training.bc``.

Batch (normalised except frames):
    frames: {camera: uint8 (B, m, 3, H, W)}, cameras in sorted name order
    state:  (B, D_state)         text: (B, D_text)
    action: (B, h, A)            action_is_pad: (B, h) bool, True = beyond the episode end
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from einops import rearrange
from torch import nn

from vidman.config import WindowConfig
from vidman.data.pixels import pool_text, to_uint8
from vidman.data.normalize import Normalizer
from vidman.errors import InvalidInput
from vidman.models.init import init_linears_
from vidman.models.policy import History, Policy, PolicyDirConfig

FORMAT = "vidman-bc-policy/2"  # config.json: BCPolicyConfig; model.safetensors: net.* + text.*
LEGACY_FORMAT = "vidman-bc-policy/1"  # before it: the network alone in model.safetensors, text_cache.safetensors


@dataclass
class BCConfig:
    """Inputs, outputs and size of the image behaviour-cloning baseline."""

    image_size: int = 64  # H = W of the frames; 64 px keeps a CPU epoch short
    cameras: int = 1  # number of cameras in the batch (their names are sorted for a fixed order)
    history: int = 2  # m: history frames per camera, stacked on channels (same m as VidMan)
    channels: tuple[int, ...] = (32, 64, 128, 128)  # CNN widths; each conv halves the resolution
    state_dim: int = 4  # proprioception (Meta-World: hand xyz + gripper opening)
    text_dim: int = 384  # instruction embedding width (all-MiniLM-L6-v2: 384)
    action_dim: int = 4  # A: Meta-World xyz delta + gripper
    chunk: int = 10  # h: actions regressed at once (same chunk as VidMan's head)
    hidden: int = 256  # width of the per-camera feature and of the MLP
    dropout: float = 0.1  # the same regularisation as the paper's stage 2

    def __post_init__(self) -> None:
        self.channels = tuple(self.channels)
        for name in ("image_size", "cameras", "history", "state_dim", "text_dim", "action_dim", "chunk", "hidden"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"BCConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.channels or min(self.channels) < 1:
            raise InvalidInput(f"BCConfig.channels must be non-empty positive widths, got {self.channels}")
        if self.image_size % (2 ** len(self.channels)):
            raise InvalidInput(
                f"BCConfig.image_size={self.image_size} must be divisible by 2**len(channels)={2 ** len(self.channels)}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise InvalidInput(f"BCConfig.dropout must be in [0, 1), got {self.dropout}")

    @property
    def feature_size(self) -> int:
        """Spatial side of the last CNN feature map."""
        return self.image_size // 2 ** len(self.channels)


BC_PRESETS = {
    "tiny": BCConfig(channels=(8, 16, 16), hidden=64, chunk=4),  # tests
    "small": BCConfig(),  # 64 px, CPU training
}


def conv_block(c_in: int, c_out: int) -> nn.Sequential:
    """3x3 stride-2 conv, GroupNorm, SiLU: halves H and W."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(min(8, c_out), c_out), nn.SiLU())


class BCPolicyNet(nn.Module):
    """Shared CNN per camera (m frames on channels) + state + text -> MLP -> (B, h, A)."""

    def __init__(self, cfg: BCConfig) -> None:
        super().__init__()
        self.cfg = cfg
        widths = (3 * cfg.history, *cfg.channels)
        self.cnn = nn.Sequential(*[conv_block(a, b) for a, b in zip(widths[:-1], widths[1:])])
        # Flatten keeps where things are (global pooling would discard it); one linear per camera view.
        self.img_proj = nn.Linear(cfg.channels[-1] * cfg.feature_size**2, cfg.hidden)
        self.state_proj = nn.Linear(cfg.state_dim, cfg.hidden)
        self.text_proj = nn.Linear(cfg.text_dim, cfg.hidden)
        self.mlp = nn.Sequential(
            nn.Linear((cfg.cameras + 2) * cfg.hidden, cfg.hidden), nn.SiLU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, cfg.hidden), nn.SiLU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, cfg.chunk * cfg.action_dim),
        )
        self.initialize_weights()

    def initialize_weights(self) -> None:
        # Convs: PyTorch's default Kaiming-uniform suits SiLU; keep it.
        # Linear layers: Xavier-uniform weights, zero biases.
        init_linears_(self)
        # Output layer: small, so the first chunk predicted is ~0 = the mean normalised action.
        nn.init.normal_(self.mlp[-1].weight, std=1e-3)

    def _check(self, batch: dict) -> None:
        cfg = self.cfg
        frames = batch.get("frames")
        if not isinstance(frames, dict) or len(frames) != cfg.cameras:
            got = sorted(frames) if isinstance(frames, dict) else type(frames).__name__
            raise ValueError(f"batch['frames'] must map {cfg.cameras} camera name(s) to frames, got {got}")
        want = (cfg.history, 3, cfg.image_size, cfg.image_size)
        for cam, x in frames.items():
            if x.dtype != torch.uint8 or x.ndim != 5 or tuple(x.shape[1:]) != want:
                raise ValueError(f"batch['frames'][{cam!r}] must be uint8 (B, {', '.join(map(str, want))}), got {x.dtype} {tuple(x.shape)}")
        for key, dim in (("state", cfg.state_dim), ("text", cfg.text_dim)):
            if key not in batch:
                raise ValueError(f"batch is missing {key!r}")
            if batch[key].ndim != 2 or batch[key].shape[1] != dim:
                raise ValueError(f"batch[{key!r}] must be (B, {dim}), got {tuple(batch[key].shape)}")

    def chunk(self, batch: dict) -> torch.Tensor:
        """Predicted normalised action chunk (B, h, A), with gradients (``predict`` is its inference form)."""
        self._check(batch)
        cams = sorted(batch["frames"])
        x = torch.stack([batch["frames"][c] for c in cams], dim=1)  # (B, K, m, 3, H, W) uint8
        B, K = x.shape[:2]
        x = rearrange(x, "b k m c h w -> (b k) (m c) h w").float() / 255.0  # (B*K, 3m, H, W) in [0, 1]
        f = self.cnn(x)  # (B*K, C, H', W')
        f = self.img_proj(rearrange(f, "(b k) c h w -> b k (c h w)", b=B, k=K))  # (B, K, D)
        z = torch.cat([rearrange(f, "b k d -> b (k d)"), self.state_proj(batch["state"]), self.text_proj(batch["text"])], dim=-1)
        out = self.mlp(z)  # (B, h*A)
        return rearrange(out, "b (h a) -> b h a", h=self.cfg.chunk)  # (B, h, A)

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """The training contract of every policy network (``VidManNet.forward`` too): (loss, metrics).
        MSE on normalised actions over the steps inside the episode."""
        pred = self.chunk(batch)  # (B, h, A)
        target = batch["action"]
        if target.shape != pred.shape:
            raise ValueError(f"batch['action'] must be {tuple(pred.shape)}, got {tuple(target.shape)}")
        pad = batch.get("action_is_pad")
        if pad is None:
            raise ValueError("batch is missing 'action_is_pad' (B, h) bool")
        if pad.shape != pred.shape[:2]:
            raise ValueError(f"batch['action_is_pad'] must be {tuple(pred.shape[:2])}, got {tuple(pad.shape)}")
        target = target.masked_fill(pad[..., None], 0.0)  # whatever padding holds (even NaN) cannot leak
        w = (~pad).to(pred.dtype)[..., None]  # (B, h, 1)
        err = (pred - target).pow(2) * w  # (B, h, A)
        loss = err.sum() / (w.sum() * pred.shape[-1]).clamp_min(1.0)
        return loss, {"action_loss": float(loss.detach()), "valid_steps": float(w.sum())}

    @torch.no_grad()
    def predict(self, batch: dict) -> torch.Tensor:
        """Normalised action chunk (B, h, A) from a batch without actions; call ``eval()`` first."""
        return self.chunk(batch)


@dataclass(kw_only=True)
class BCPolicyConfig(PolicyDirConfig):
    """config.json of a BC model directory: the network, its window, the training instructions, the text encoder, fps."""

    bc: BCConfig  # the network (BCPolicyNet)
    window: WindowConfig  # bc_window: every camera (wrist included) with m history frames, no future

    def __post_init__(self) -> None:
        super().__post_init__()
        b, w = self.bc, self.window
        if b.cameras != len(w.cameras) or b.history != w.history or b.chunk != w.chunk:
            raise InvalidInput(f"BCConfig (cameras={b.cameras}, history={b.history}, chunk={b.chunk}) "
                               f"disagrees with the window {w}")

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.window.cameras)

    @property
    def history_cameras(self) -> tuple[str, ...]:
        return self.cameras

    @property
    def executed_steps(self) -> int:
        return min(self.window.interval, self.window.chunk)  # VidMan's receding horizon

    @property
    def temporal_ensemble(self) -> float:
        return 0.0

    @property
    def text_shape(self) -> tuple[int, int]:
        """(L, D) of an instruction: one pooled token of the text encoder's width."""
        return 1, self.bc.text_dim


class BCPolicy(Policy):
    """BC network + Normalizer + pooled instruction embeddings (``Policy``): ``BCPolicy(config, normalizer)``
    builds the network of ``config.bc`` (or takes ``net``, a trained one of that config)."""

    policy_type = "bc"
    FORMAT = FORMAT
    LEGACY_FORMAT = LEGACY_FORMAT
    DESCRIPTION = "BC policy"
    config_class = BCPolicyConfig

    def __init__(self, config: BCPolicyConfig, normalizer: Normalizer | None = None, *, net: BCPolicyNet | None = None,
                 device: str | torch.device = "cpu", seed: int = 0):
        net = net if net is not None else BCPolicyNet(config.bc)
        if net.cfg != config.bc:
            raise InvalidInput(f"BCPolicy: the network's BCConfig {net.cfg} differs from config.bc {config.bc}")
        super().__init__(config, net, normalizer, device, seed)

    # -- text: one pooled vector per instruction ------------------------------------------------
    @staticmethod
    def convert_text(emb: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pooled embedding as a one-token encoding: (1, D_text), (1,)."""
        return pool_text(emb.float().cpu(), mask.cpu()), torch.ones(1, dtype=torch.bool)

    def _text(self, instruction: str) -> torch.Tensor:
        return self.instructions.get(instruction)[0][0].to(self.device)  # (D_text,)

    # -- the model code -------------------------------------------------------------------------
    def observation_batch(self, obs: dict, history: History) -> dict:
        """Model batch (B=1) for one observation, updating ``history`` with its frames."""
        steps = self.observe(obs, history)  # m stored steps, oldest first
        frames = {}
        for c in self.window.cameras:
            raw = torch.as_tensor(np.stack([history.raw[s][c] for s in steps]))  # (m, H, W, 3)
            frames[c] = to_uint8(raw, self.cfg.image_size)[None].to(self.device)  # (1, m, 3, S, S)
        return {"frames": frames, "state": self.normalized_state(obs), "text": self._text(obs["instruction"])[None]}

    def sample_chunk(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """Normalised chunk (B, h, A): one deterministic regression (``generator`` is unused)."""
        return self.net.predict(batch)
