"""VidMan-GPT (models/gpt.py): frame-causal attention, next-frame training, the STDiT's parameter count,
the stage-1 model directory, and stage 2 (adapters + action head) on this backbone."""
import copy
import dataclasses
import json

import numpy as np
import pytest
import torch

from vidman.config import WindowConfig
from vidman.errors import InvalidInput
from vidman.models.gpt import FrameGPT, GPTWorldModel, frame_causal_mask, parameter_count
from vidman.models.stdit import STDiT
from vidman.models.world_model import build_world_model, load_world_model, save_world_model

from tests.helpers.tiny import random_obs, tiny_policy, tiny_world


def batch(cfg, b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    T = cfg.frames_per_sample
    return {"video": torch.randn(b, 4, T, 4, 4, generator=g), "video_is_pad": torch.zeros(b, T, dtype=torch.bool),
            "text": torch.randn(b, 1, 8, generator=g), "text_mask": torch.ones(b, 1, dtype=torch.bool)}


def _live(model: GPTWorldModel) -> GPTWorldModel:
    """A world model whose output depends on its input (a fresh one outputs exactly zero)."""
    torch.manual_seed(1)
    for p in [*model.net.final_linear.parameters(), *(b.cross_attn.proj.weight for b in model.net.blocks)]:
        torch.nn.init.normal_(p, std=0.1)
    return model.eval()


def test_the_mask_orders_frame_times_across_stacked_cameras():
    per, S = 4, 2  # two cameras stacked along time: frames 0..3 are camera a's, 4..7 camera b's
    mask = frame_causal_mask(torch.arange(8), per, S).view(8, S, 8, S)[:, 0, :, 0]  # (query frame, key frame)
    time = torch.arange(8) % per
    assert torch.equal(mask, time[None, :] <= time[:, None])
    assert mask[5, 1] and mask[1, 5] and not mask[5, 2] and not mask[0, 5]  # other cameras of the same time too


def test_a_later_frame_never_changes_the_outputs_of_earlier_frames():
    """Frame-causal: perturbing every camera's frame at time t + 1 leaves the outputs at times <= t
    exactly as they were (two cameras, so the causality is over frame time, not stacked index), while
    within a frame the attention is full."""
    cfg = tiny_world(cameras=("a", "b"), gpt=True)
    m = _live(build_world_model(cfg))
    b = batch(cfg, b=2)
    per = cfg.window.num_frames
    time = torch.arange(cfg.frames_per_sample) % per
    with torch.no_grad():
        base = m.net(b["video"], b["text"], b["text_mask"])
        for t in range(per - 1):
            v = b["video"].clone()
            v[:, :, time == t + 1] += torch.randn_like(v[:, :, time == t + 1])
            out = m.net(v, b["text"], b["text_mask"])
            assert torch.equal(out[:, :, time <= t], base[:, :, time <= t]), t
            assert not torch.allclose(out[:, :, time == t + 1], base[:, :, time == t + 1])
        v = b["video"].clone()
        v[:, :, 1, 0, 0] += 5.0  # one latent pixel of frame 1 (one token) ...
        out = m.net(v, b["text"], b["text_mask"])
    assert not torch.allclose(out[:, :, 1, 3, 3], base[:, :, 1, 3, 3])  # ... reaches the frame's other tokens


def test_the_history_pass_of_stage2_is_the_full_windows_history():
    """Stage 2 runs the GPT on the history frames alone: their block outputs equal the full window's."""
    cfg = tiny_world(cameras=("a", "b"), gpt=True)
    m = _live(build_world_model(cfg))
    b = batch(cfg, b=2)
    with torch.no_grad():
        full = m.net.prepare(b["video"], b["text"], b["text_mask"], drop_caption=torch.zeros(2, dtype=torch.bool))
        hist = m.history_state(b["video"], b["text"], b["text_mask"])
        S = 4  # 2x2 tokens per frame
        keep = cfg.history_mask().repeat_interleave(S)
        x, h = full.tokens, hist.tokens
        assert torch.equal(x[:, keep], h)
        for i in range(len(m.net.blocks)):
            x, h = m.net.block(i, x, full), m.net.block(i, h, hist)
            assert torch.allclose(x[:, keep], h, atol=1e-6), i


def _preset_world(name, backbone):
    """The world model ``pretrain --preset NAME`` builds: an 8x VAE with 4 channels at the preset's image
    size, and its text encoder's caption shape."""
    from vidman.training.presets import run_preset
    from vidman.training.stages import world_config_for

    p = run_preset(name)
    text = {"minilm": (1, 384), "clip": (1, 512), "t5": (120, 4096)}[p.text_encoder]
    side = p.image_size // 8
    return world_config_for(WindowConfig(), p, (4, side, side), text, backbone=backbone)


@pytest.mark.parametrize("preset", ["tiny", "small", "paper"])
def test_the_gpt_has_the_stdits_parameter_count_token_grid_width_and_depth(preset):
    stdit, gpt = _preset_world(preset, "stdit"), _preset_world(preset, "gpt")
    assert gpt.gpt is not None and stdit.gpt is None
    assert dataclasses.replace(gpt, gpt=None) == stdit  # the same shape: only the backbone differs
    with torch.device("meta"):  # the paper's size too, without allocating it
        n_stdit, n_gpt = parameter_count(STDiT(stdit.stdit)), parameter_count(build_world_model(gpt).net)
    ratio = n_gpt / n_stdit
    print(f"{preset}: STDiT {n_stdit:,} parameters, VidMan-GPT {n_gpt:,} (ratio {ratio:.4f}, "
          f"MLP ratio {gpt.gpt.mlp_ratio:.3f} against STDiT's {stdit.stdit.mlp_ratio})")
    assert abs(ratio - 1) < 0.10
    assert abs(ratio - 1) < 0.001  # matched to one MLP unit per block


def test_a_fresh_residual_gpt_predicts_the_copy_of_the_current_frame_and_training_lowers_the_loss():
    torch.manual_seed(0)
    cfg = tiny_world(gpt=True, residual=True, loss_frames="all")
    m = build_world_model(cfg)
    b = batch(cfg, b=4)
    pred = m.sample(b["video"], b["text"], b["text_mask"])
    m_hist = cfg.window.history
    assert torch.equal(pred[:, :, :m_hist], b["video"][:, :, :m_hist])  # the history is kept
    assert torch.equal(pred[:, :, m_hist:], b["video"][:, :, m_hist - 1:m_hist].expand_as(pred[:, :, m_hist:]))
    # a learnable next frame: each frame is the previous one, shifted by a fixed amount
    b["video"] = b["video"][:, :, :1] + torch.arange(4.0).view(1, 1, 4, 1, 1) * 0.5
    m.train()
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss, _ = m(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0], losses
    m.eval()
    pred = m.sample(b["video"], b["text"], b["text_mask"])  # the rollout follows the learnt motion
    copy_err = (b["video"][:, :, m_hist:] - b["video"][:, :, m_hist - 1:m_hist]).pow(2).mean()
    assert (pred[:, :, m_hist:] - b["video"][:, :, m_hist:]).pow(2).mean() < 0.5 * copy_err


def test_the_loss_skips_padded_and_history_targets():
    cfg = tiny_world(gpt=True)  # loss_frames="future": the targets are frames 2 and 3 (m = n = 2)
    m = _live(build_world_model(cfg))
    b = batch(cfg)
    b["video_is_pad"][:, 3] = True  # a padded (clamped) target carries no signal: frame 2 alone counts
    loss, _ = m(b)
    with torch.no_grad():
        nxt = m.next_frames(b["video"], b["text"], b["text_mask"])  # at frame t: frame t + 1
    assert torch.allclose(loss, (nxt[:, :, 1] - b["video"][:, :, 2]).pow(2).mean())


def test_save_and_load_roundtrip(tmp_path):
    from vidman.models.text import TextConfig
    from vidman.models.vae import FrameTokenizer, VAEConfig

    cfg = tiny_world(gpt=True)
    m = _live(build_world_model(cfg))
    tok = FrameTokenizer.from_config(VAEConfig(image_size=16, block_out_channels=(8, 8, 8), norm_num_groups=4))
    save_world_model(m, tmp_path / "model", tok, TextConfig(), 16)
    meta = json.loads((tmp_path / "model" / "config.json").read_text())
    assert meta["world"]["gpt"] == {"mlp_ratio": cfg.gpt.mlp_ratio}
    loaded, _, _, size = load_world_model(tmp_path)
    assert isinstance(loaded, GPTWorldModel) and loaded.cfg == cfg and size == 16
    b = batch(cfg)
    assert torch.equal(loaded.sample(b["video"], b["text"], b["text_mask"]), m.sample(b["video"], b["text"], b["text_mask"]))


# -- stage 2 on the GPT backbone -------------------------------------------------------------------

def _policy_cfg(**kw):
    from vidman.models.action_head import ActionHeadConfig
    from vidman.models.adapter import AdapterConfig
    from vidman.models.vidman import PolicyConfig

    world = tiny_world(gpt=True)
    head = ActionHeadConfig(action_dim=3, chunk=4, cond_dim=32, hidden=32, depth=1, heads=2, dropout=0.0)
    return PolicyConfig(world=world, state_dim=2, action_dim=3, image_size=16, head=head,
                        adapter=AdapterConfig(hidden_size=32, num_heads=2, dropout=0.0, gate_init=kw.pop("gate_init", 6.0)),
                        **kw)


def _stage2_batch(b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"video": torch.randn(b, 4, 4, 4, 4, generator=g), "video_is_pad": torch.zeros(b, 4, dtype=torch.bool),
            "text": torch.randn(b, 1, 8, generator=g), "text_mask": torch.ones(b, 1, dtype=torch.bool),
            "state": torch.randn(b, 2, generator=g), "action": torch.rand(b, 4, 3, generator=g) * 2 - 1,
            "action_is_pad": torch.zeros(b, 4, dtype=torch.bool)}


class _Source:
    def __init__(self, batch):
        self.b = batch

    def __len__(self):
        return self.b["video"].shape[0]

    def batch(self, idx):
        return {k: v[torch.as_tensor(idx)] for k, v in self.b.items()}


def test_stage2_reads_the_history_tokens_only_and_trains(tmp_path):
    from vidman.models.vidman import VidManNet
    from vidman.training.trainer import TrainConfig, train

    torch.manual_seed(0)
    net = VidManNet(_policy_cfg())
    b = _stage2_batch()
    net.eval()
    with torch.no_grad():
        a = net.action_tokens(b)
        v = {**b, "video": b["video"].clone()}
        v["video"][:, :, 2:] = torch.randn_like(v["video"][:, :, 2:])  # the future frames: never read
        assert torch.equal(net.action_tokens(v), a)
        v["video"][:, :, 1] += 1.0  # the current frame is
        assert not torch.equal(net.action_tokens(v), a)
    stage1 = copy.deepcopy(net.world.state_dict())
    train(net, _Source(b), TrainConfig(steps=12, batch_size=4, lr=3e-3, progress=False, ema_decay=0, log_every=1), tmp_path,
          params=net.trainable_parameters())
    losses = [json.loads(line)["loss"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 12 and np.isfinite(losses).all() and np.mean(losses[-3:]) < np.mean(losses[:3]), losses
    assert any(not torch.equal(stage1[k], v) for k, v in net.world.state_dict().items())  # the backbone trains too


def test_stage2_cotrain_adds_the_next_frame_loss_and_stdit_only_settings_are_refused():
    from vidman.models.vidman import VidManNet

    torch.manual_seed(0)
    loss, metrics = VidManNet(_policy_cfg(variant="cotrain")).train()(_stage2_batch())
    assert torch.isfinite(loss) and "video_loss" in metrics
    for kw in ({"variant": "no_adapter"}, {"future_input": "zeros"}, {"future_input": "clean"}):
        with pytest.raises(InvalidInput, match="VidMan-GPT"):
            _policy_cfg(**kw)


def test_a_gpt_policy_acts_through_the_policy_interface_and_survives_a_roundtrip(tmp_path):
    from vidman.models.policy import load_policy

    pol = tiny_policy(gpt=True, chunk=5)
    assert isinstance(pol.net.world, GPTWorldModel)
    obs = random_obs()
    chunk = pol.predict_action_chunk(obs)
    assert chunk.shape == (5, 4) and np.isfinite(chunk).all()
    pol.reset()
    assert pol.select_action(obs).shape == (4,)
    pol.save_pretrained(tmp_path / "model")
    again = load_policy(tmp_path / "model")
    assert isinstance(again.net.world, GPTWorldModel) and again.cfg.world.gpt == pol.cfg.world.gpt
    assert np.allclose(again.predict_action_chunk(obs), pol.predict_action_chunk(obs), atol=1e-6)


def test_a_temporal_patch_is_refused():
    cfg = tiny_world(gpt=True)
    shape = dataclasses.replace(cfg.stdit, patch_size=(2, 2, 2))
    with pytest.raises(InvalidInput, match="temporal patch of 1"):
        FrameGPT(shape, cfg.gpt, 4)


def test_fsdp_shards_each_gpt_block_and_adapter():
    from vidman.models.gpt import GPTBlock
    from vidman.models.vidman import VidManNet
    from vidman.training.fsdp import fsdp_units

    units = fsdp_units(VidManNet(_policy_cfg()))
    assert sum(isinstance(u, GPTBlock) for u in units) == 2 and len(units) == 4  # 2 blocks + 2 adapters
