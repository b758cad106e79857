"""Stage 2, the dynamics-modulated action stage: the VidMan policy (NeurIPS 2024, Sec. 3.3).

The stage-1 STDiT runs once per action chunk with its diffusion step fixed at k = K and pure
Gaussian noise in place of the future latents (no video denoising at inference). After every block
a gated self-attention adapter lets h learnable action tokens read that block's tokens plus the
proprioception token and the wrist-camera tokens; the final action tokens V_action condition a small
diffusion action head that denoises a normalised action chunk.

Switches for the paper's ablations (all config fields):
  * ``future_input``: "noise" (paper), "zeros", or "clean" (ground-truth future latents; offline only).
  * ``variant``: "adapter" (paper), "no_adapter" (action tokens concatenated to the observation
    tokens before the blocks and carried through them), "cotrain" (adds the stage-1 video loss).
  * ``freeze_backbone``: train only adapters, embedders and head.
  * ``world.gpt`` set: the backbone is VidMan-GPT (models/gpt.py), the paper's next-frame baseline; it
    runs once on the history frames alone (no future stand-in, no diffusion step), read by the same
    adapters, action tokens and head.

Closed loop: ``VidManPolicy`` is a ``Policy`` (models/policy.py), whose ``select_action`` runs a
receding-horizon queue over ``predict_action_chunk``; the VAE encodes only the current frame, and
the history frames' latents are kept in the episode's ``History``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from einops import rearrange
from torch import nn

from vidman.config import WindowConfig
from vidman.data.normalize import Normalizer
from vidman.data.windows import with_videos
from vidman.errors import InvalidInput, MissingInput
from vidman.models.action_head import ActionHeadConfig, DiffusionActionHead
from vidman.models.adapter import AdapterConfig, GatedSelfAttentionAdapter
from vidman.models.policy import History, Policy, PolicyDirConfig
from vidman.models.stdit import STDiTBlock, modulate, spatial_pos_embed
from vidman.models.world_model import WorldModelConfig, build_world_model, history_condition

FORMAT = "vidman-policy/2"  # config.json: VidManPolicyConfig; model.safetensors: net.* + text.*
LEGACY_FORMAT = "vidman-policy/1"  # before it: the network alone in model.safetensors, text_cache.safetensors
FUTURE_INPUTS = ("noise", "zeros", "clean")
VARIANTS = ("adapter", "no_adapter", "cotrain")


@dataclass
class PolicyConfig:
    world: WorldModelConfig  # the stage-1 model this policy reuses
    state_dim: int = 4  # proprioception width (Meta-World: hand xyz + gripper); 0 = the data has none
    action_dim: int = 4  # action width (Meta-World: xyz delta + gripper)
    image_size: int = 64  # frames are resized to this before the VAE
    head: ActionHeadConfig | None = None  # diffusion action head; None = defaults sized from the backbone
    adapter: AdapterConfig | None = None  # layer-wise adapters; None = defaults sized from the backbone
    variant: str = "adapter"  # "adapter" | "no_adapter" | "cotrain"
    future_input: str = "noise"  # what stands in for the future latents: "noise" | "zeros" | "clean"
    freeze_backbone: bool = False  # train only adapters + head (paper: faster convergence, lower accuracy)
    fixed_k: int = -1  # backbone diffusion step in stage 2; -1 = K-1, the last (pure-noise) step
    cotrain_weight: float = 1.0  # weight of the video loss for variant="cotrain"
    n_action_steps: int = 0  # actions executed per chunk in closed loop; 0 = the frame interval s
    temporal_ensemble: float = 0.0  # >0: ACT-style exponential temporal ensembling with this coefficient
    wrist_patch: int = 0  # patch size of the wrist-camera latent tokenizer; 0 = the STDiT's spatial patch
    wrist_history: bool = False  # wrist tokens of the m history frames too (as image BC sees), not only the current one

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise InvalidInput(f"PolicyConfig.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.future_input not in FUTURE_INPUTS:
            raise InvalidInput(f"PolicyConfig.future_input must be one of {FUTURE_INPUTS}, got {self.future_input!r}")
        s = self.world.stdit
        w = self.world.window
        if self.wrist_patch == 0:
            self.wrist_patch = s.patch_size[1]
        if self.head is None:
            self.head = ActionHeadConfig(action_dim=self.action_dim, chunk=w.chunk, cond_dim=s.hidden_size,
                                         state_dim=self.state_dim)
        if self.adapter is None:
            self.adapter = AdapterConfig(hidden_size=s.hidden_size, num_heads=s.num_heads)
        if self.head.state_dim not in (0, self.state_dim):
            raise InvalidInput(f"ActionHeadConfig.state_dim={self.head.state_dim} must be 0 (no proprio in the head) "
                               f"or the policy's state_dim={self.state_dim}")
        if (self.head.action_dim, self.head.chunk, self.head.cond_dim) != (self.action_dim, w.chunk, s.hidden_size):
            raise InvalidInput(
                f"ActionHeadConfig (action_dim, chunk, cond_dim)={(self.head.action_dim, self.head.chunk, self.head.cond_dim)} "
                f"must equal {(self.action_dim, w.chunk, s.hidden_size)} from the policy/window/backbone"
            )
        if self.world.gpt is not None and (self.variant == "no_adapter" or self.future_input != "noise"):
            raise InvalidInput(f"PolicyConfig: a VidMan-GPT backbone (models/gpt.py) reads the history frames alone, with "
                               f"adapters: variant={self.variant!r} and future_input={self.future_input!r} are STDiT's; "
                               "use variant 'adapter' or 'cotrain' and future_input 'noise'")
        if self.n_action_steps < 0 or self.n_action_steps > w.chunk:
            raise InvalidInput(f"PolicyConfig.n_action_steps must be in [0, chunk={w.chunk}], got {self.n_action_steps}")

    @property
    def k(self) -> int:
        return self.world.num_train_timesteps - 1 if self.fixed_k < 0 else self.fixed_k

    @property
    def executed_steps(self) -> int:
        return self.n_action_steps or min(self.world.window.interval, self.world.window.chunk)


def block_with_extra_tokens(block: STDiTBlock, x: torch.Tensor, extra: torch.Tensor, y: torch.Tensor,
                            t_mod: torch.Tensor, y_mask: torch.Tensor | None, T: int, S: int,
                            tpe: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """One STDiT block that also carries E extra tokens (B, E, C), the "no_adapter" ablation.

    The extra tokens (action queries + context) query [extra; every observation token] in the
    spatial attention, while the observation tokens never see them, so ``x`` comes out exactly as
    the plain block makes it; they skip the temporal attention and share the per-token
    cross-attention and MLP with the stream. Returns (x (B, T*S, C), extra (B, E, C))."""
    shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = block.modulation(t_mod)  # (B, 1, C) each
    x_m = modulate(block.norm1(x), shift_msa, scale_msa)  # (B, T*S, C)
    q, k, v = block.attn.qkv_heads(rearrange(x_m, "b (t s) c -> (b t) s c", t=T, s=S))  # ((B T), h, S, d)
    x_s = rearrange(block.attn.attend(q, k, v), "(b t) s c -> b (t s) c", t=T)
    qe, ke, ve = block.attn.qkv_heads(modulate(block.norm1(extra), shift_msa, scale_msa))  # (B, h, E, d)
    k_all = torch.cat([ke, rearrange(k, "(b t) h s d -> b h (t s) d", t=T)], dim=2)  # (B, h, E+T*S, d)
    v_all = torch.cat([ve, rearrange(v, "(b t) h s d -> b h (t s) d", t=T)], dim=2)
    extra = extra + gate_msa * block.attn.attend(qe, k_all, v_all)  # (B, E, C)
    x = x + gate_msa * x_s
    x = x + gate_msa * block.temporal(x, T, S, tpe)  # (B, T*S, C)
    n_obs = x.shape[1]
    x = block.per_token(torch.cat([x, extra], dim=1), y, y_mask, shift_mlp, scale_mlp, gate_mlp)  # (B, T*S+E, C)
    return x[:, :n_obs], x[:, n_obs:]


class VidManNet(nn.Module):
    """The trainable stage-2 network: backbone + adapters + action queries + embedders + head."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        s = cfg.world.stdit
        c = s.hidden_size
        self.world = build_world_model(cfg.world)  # VideoWorldModel, or GPTWorldModel for VidMan-GPT
        self.action_queries = nn.Parameter(torch.randn(cfg.world.window.chunk, c) * 0.02)  # Q_action (h, C)
        # no proprio token at all when the data has no observation.state (state_dim 0)
        self.proprio_embed = nn.Sequential(nn.Linear(cfg.state_dim, c), nn.SiLU(), nn.Linear(c, c)) if cfg.state_dim else None
        self.wrist_embed = nn.Conv2d(s.in_channels, c, kernel_size=cfg.wrist_patch, stride=cfg.wrist_patch)
        gh, gw = s.input_size[1] // cfg.wrist_patch, s.input_size[2] // cfg.wrist_patch
        # wrist tokens start with the backbone's 2D sin-cos positions (a zero table told the adapters
        # nothing about where in the wrist image a token came from); learned from there
        pos = spatial_pos_embed(c, gh, gw).float()  # (gh*gw, C)
        rows = max(len(cfg.world.window.wrist_cameras), 1) * (cfg.world.window.history if cfg.wrist_history else 1)
        self.wrist_pos = nn.Parameter(pos[None].repeat(rows, 1, 1))  # (cameras [x history frames], P, C)
        self.adapters = nn.ModuleList([GatedSelfAttentionAdapter(cfg.adapter) for _ in range(s.depth)])
        self.head = DiffusionActionHead(cfg.head)
        if cfg.freeze_backbone:
            self.world.net.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.cfg.freeze_backbone:
            self.world.net.eval()  # a frozen backbone also keeps its dropout off
        return self

    def backbone_input(self, video: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """[future stand-in ; zero-padded history] on channels: (B, C, T, H, W) -> (B, 2C, T, H, W)."""
        cond = history_condition(video, self.world.hist_mask)
        if self.cfg.future_input == "noise":
            x = torch.randn(video.shape, generator=generator, device=video.device, dtype=video.dtype)
        elif self.cfg.future_input == "zeros":
            x = torch.zeros_like(video)
        else:  # "clean": the true latents of all frames (the paper's leakage ablation), as stage 1 diffused them
            x = self.world.to_diffused(video)
        return torch.cat([x, cond], dim=1)

    def context_tokens(self, batch: dict) -> torch.Tensor:
        """Extra keys/values for the adapters: proprio token + wrist tokens, (B, 1 + Nw*P, C) ((B, Nw*P, C)
        without proprioception)."""
        toks = [self.proprio_embed(batch["state"])[:, None]] if self.proprio_embed is not None else []  # (B, 1, C)
        if "wrist" in batch:
            b, nw = batch["wrist"].shape[:2]
            w = self.wrist_embed(batch["wrist"].flatten(0, 1))  # (B*Nw, C, h', w')
            w = w.flatten(2).transpose(1, 2).unflatten(0, (b, nw)) + self.wrist_pos[:nw]  # (B, Nw, P, C)
            toks.append(w.flatten(1, 2))
        if not toks:  # neither proprioception nor a wrist camera: no extra context
            return batch["video"].new_zeros(batch["video"].shape[0], 0, self.action_queries.shape[1])
        return torch.cat(toks, dim=1)

    def backbone_state(self, batch: dict, generator: torch.Generator | None = None):
        """The embedded input of the one backbone pass: the STDiT's at k = K over [future stand-in ; history]
        (an STDiTState), or VidMan-GPT's over the history frames alone (a GPTState: a frame-causal
        backbone's history tokens do not depend on what follows them, so no future stand-in is fed)."""
        video = batch["video"]  # (B, C, T, H, W)
        if self.cfg.world.gpt is not None:
            return self.world.history_state(video, batch["text"], batch.get("text_mask"))
        b = video.shape[0]
        k = torch.full((b,), self.cfg.k, device=video.device, dtype=torch.long)
        no_drop = torch.zeros(b, dtype=torch.bool, device=video.device)
        return self.world.net.prepare(self.backbone_input(video, generator), k, batch["text"], batch.get("text_mask"),
                                      drop_caption=no_drop)

    def action_tokens(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """One backbone pass (the STDiT's at k = K) -> V_action (B, h, C)."""
        b = batch["video"].shape[0]
        net = self.world.net
        state = self.backbone_state(batch, generator)
        tokens = state.tokens  # (B, T*S, C)
        ctx = self.context_tokens(batch)  # (B, E, C)
        q = self.action_queries.expand(b, -1, -1)  # (B, h, C)
        if self.cfg.variant == "no_adapter":
            extra = torch.cat([q, ctx], dim=1)  # (B, h+E, C)
            for i, blk in enumerate(net.blocks):
                tokens, extra = net.checkpointed(block_with_extra_tokens, blk, tokens, extra, *net.block_inputs(i, state))
            return extra[:, : q.shape[1]]
        for i, adapter in enumerate(self.adapters):
            tokens = net.block(i, tokens, state)
            q = adapter(q, torch.cat([tokens, ctx], dim=1))
        return q

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        cond = self.action_tokens(batch)
        loss, metrics = self.head.loss(batch["action"], cond, ~batch["action_is_pad"], state=self._head_state(batch))
        if self.cfg.variant == "cotrain":  # on the demos' windows, and on action-free videos' if given
            video_loss, _ = self.world(with_videos(batch, batch.get("cotrain")))
            metrics["video_loss"] = video_loss.detach()
            loss = loss + self.cfg.cotrain_weight * video_loss
        return loss, metrics

    def sample_actions(self, batch: dict, generator=None, steps=None, scheduler="ddim") -> torch.Tensor:
        """Normalised action chunk (B, h, A) for a batch of pre-encoded observations."""
        return self.head.sample(self.action_tokens(batch, generator), generator=generator, steps=steps, scheduler=scheduler,
                                state=self._head_state(batch))

    def _head_state(self, batch: dict) -> torch.Tensor | None:
        return batch["state"] if self.cfg.head.state_dim else None

    def trainable_parameters(self) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in self.named_parameters() if p.requires_grad]


@dataclass(kw_only=True)
class VidManPolicyConfig(PolicyDirConfig):
    """config.json of a VidMan model directory: the network, the training instructions, the text encoder, fps."""

    policy: PolicyConfig  # the network (VidManNet): backbone, adapters, head, window
    input_image_size: int | list | dict | None = None  # frame size(s) of the training data (what robots should send)

    @property
    def window(self) -> WindowConfig:
        return self.policy.world.window

    @property
    def cameras(self) -> tuple[str, ...]:
        """What an observation must carry: the video cameras, then the wrist cameras."""
        return (*self.window.cameras, *self.window.wrist_cameras)

    @property
    def history_cameras(self) -> tuple[str, ...]:
        """The frames read again at later steps (the wrist camera's too with ``wrist_history``)."""
        return self.cameras if self.policy.wrist_history else tuple(self.window.cameras)

    @property
    def executed_steps(self) -> int:
        return self.policy.executed_steps

    @property
    def temporal_ensemble(self) -> float:
        return self.policy.temporal_ensemble

    @property
    def text_shape(self) -> tuple[int, int]:
        """(L, D) of an instruction's tokens: the STDiT's caption (model_max_length, caption_channels)."""
        s = self.policy.world.stdit
        return s.model_max_length, s.caption_channels


class VidManPolicy(Policy):
    """The deployable VidMan policy: network + VAE + text embeddings + Normalizer (``Policy``).

    ``VidManPolicy(config, normalizer, tokenizer=...)`` builds the network of ``config.policy`` (or takes
    ``net``, a trained one of that config); the VAE (``tokenizer``) is a frozen model of its own, saved
    in the model directory's vae/."""

    policy_type = "vidman"
    FORMAT = FORMAT
    LEGACY_FORMAT = LEGACY_FORMAT
    DESCRIPTION = "vidman policy"
    config_class = VidManPolicyConfig

    def __init__(self, config: VidManPolicyConfig, normalizer: Normalizer | None = None, *, tokenizer=None,
                 net: VidManNet | None = None, device: str | torch.device = "cpu", seed: int = 0):
        net = net if net is not None else VidManNet(config.policy)
        if net.cfg != config.policy:
            raise InvalidInput("VidManPolicy: the network's PolicyConfig differs from config.policy")
        self.tokenizer = tokenizer.to(device) if hasattr(tokenizer, "to") else tokenizer
        super().__init__(config, net, normalizer, device, seed)

    @property
    def input_image_size(self) -> int | list | dict | None:
        return self.config.input_image_size

    @input_image_size.setter
    def input_image_size(self, value) -> None:
        self.config.input_image_size = value

    @property
    def metadata(self) -> dict:
        return {**super().metadata, "image_size": self.input_image_size or self.cfg.image_size,
                "model_image_size": self.cfg.image_size}

    def _text(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        emb, mask = self.instructions.get(instruction)
        return emb.to(self.device), mask.to(self.device)

    # -- observation encoding -------------------------------------------------------------------
    def _encode(self, frames: np.ndarray) -> torch.Tensor:
        from vidman.data.frames import resize_frames
        if self.tokenizer is None:
            raise MissingInput("this VidManPolicy has no VAE: pass tokenizer= (or load a saved policy with from_pretrained)")
        x = torch.as_tensor(np.ascontiguousarray(frames))[None]  # (1, H, W, 3) uint8
        with torch.inference_mode():
            return self.tokenizer.encode(resize_frames(x, self.cfg.image_size).to(self.device))[0]  # (C, h, w)

    def _latent(self, history: History, step: int, cam: str) -> torch.Tensor:
        cached = history.latents.setdefault(step, {})
        if cam not in cached:
            cached[cam] = self._encode(history.raw[step][cam])
            history.encoded += 1
        return cached[cam]

    def observation_batch(self, obs: dict, history: History) -> dict:
        """Pre-encoded model batch (B=1) for one observation, updating ``history``."""
        w = self.cfg.world.window
        images = obs["images"]
        steps = self.observe(obs, history)
        frames = []
        for cam in w.cameras:
            hist = [self._latent(history, s, cam) for s in steps]  # m x (C, h, w)
            frames += hist + [torch.zeros_like(hist[0])] * w.future  # future slots: replaced by noise/zeros
        video = torch.stack(frames, dim=1)[None]  # (1, C, T, h, w)
        text, mask = self._text(obs["instruction"])
        batch = {"video": video, "state": self.normalized_state(obs), "text": text[None], "text_mask": mask[None]}
        if w.wrist_cameras and self.cfg.wrist_history:
            batch["wrist"] = torch.stack([self._latent(history, s, c) for c in w.wrist_cameras for s in steps])[None]  # (1, Nw*m, C, h, w)
        elif w.wrist_cameras:
            batch["wrist"] = torch.stack([self._encode(images[c]) for c in w.wrist_cameras])[None]  # (1, Nw, C, h, w)
        return batch

    # -- the policy API -------------------------------------------------------------------------
    def sample_chunk(self, batch: dict, generator: torch.Generator | None = None, steps: int | None = None,
                     scheduler: str = "ddim") -> torch.Tensor:
        """Normalised chunk (B, h, A): one backbone pass, then the action head's ``steps`` denoising steps."""
        return self.net.sample_actions(batch, generator=generator, steps=steps, scheduler=scheduler)

    def predict_action_chunk(self, obs: dict, history: History | None = None, steps: int | None = None,
                             scheduler: str = "ddim") -> np.ndarray:
        """Un-normalised action chunk (h, A) for one observation (``Policy.predict_action_chunk``)."""
        if self.cfg.future_input == "clean":
            raise RuntimeError("future_input='clean' needs ground-truth future frames: it is an offline-only ablation")
        return super().predict_action_chunk(obs, history, steps=steps, scheduler=scheduler)

    # -- persistence ----------------------------------------------------------------------------
    def save_files(self, tmp: Path) -> None:
        if self.tokenizer is None:
            raise MissingInput("this VidManPolicy has no VAE to save in vae/ (pass tokenizer=)")
        self.tokenizer.save_pretrained(tmp / "vae")

    @classmethod
    def saved_parts(cls, path: Path) -> dict:
        from vidman.models.vae import FrameTokenizer

        return {"tokenizer": FrameTokenizer.from_pretrained(path / "vae")}
