"""Tests for the plain image behaviour-cloning baseline: shapes, one-batch overfit, padding, bad input."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from vidman.models.bc import BC_PRESETS, BCConfig, BCPolicyNet

B = 4


def tiny_cfg(**kw) -> BCConfig:
    base = dict(image_size=32, cameras=2, history=2, channels=(8, 16, 16), state_dim=4, text_dim=12,
                action_dim=4, chunk=5, hidden=64, dropout=0.0)
    base.update(kw)
    return BCConfig(**base)


def make_batch(cfg: BCConfig, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    frames = {cam: torch.randint(0, 256, (B, cfg.history, 3, s, s), generator=g, dtype=torch.uint8)
              for cam in ("gripperPOV", "corner")[: cfg.cameras]}
    return {
        "frames": frames,
        "state": torch.randn(B, cfg.state_dim, generator=g),
        "text": torch.randn(B, cfg.text_dim, generator=g),
        "action": torch.rand(B, cfg.chunk, cfg.action_dim, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(B, cfg.chunk, dtype=torch.bool),
    }


def test_config_validation_names_bad_value():
    with pytest.raises(ValueError, match="image_size=30"):
        tiny_cfg(image_size=30)
    with pytest.raises(ValueError, match="history must be >= 1, got 0"):
        tiny_cfg(history=0)
    with pytest.raises(ValueError, match="dropout.*1.5"):
        tiny_cfg(dropout=1.5)
    assert BC_PRESETS["small"].image_size == 64


def test_shapes_and_predict():
    cfg = tiny_cfg()
    net = BCPolicyNet(cfg).eval()
    batch = make_batch(cfg)
    loss, metrics = net(batch)
    assert loss.ndim == 0 and loss.requires_grad
    assert metrics["valid_steps"] == B * cfg.chunk
    obs = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    out = net.predict(obs)
    assert out.shape == (B, cfg.chunk, cfg.action_dim) and not out.requires_grad
    # camera order is by name, not by dict insertion order
    swapped = dict(obs, frames=dict(reversed(list(obs["frames"].items()))))
    torch.testing.assert_close(net.predict(swapped), out)
    # every input is used
    for key in ("state", "text"):
        changed = dict(obs, **{key: obs[key] + 1.0})
        assert not torch.allclose(net.predict(changed), out), key
    changed = dict(obs, frames=dict(obs["frames"], corner=255 - obs["frames"]["corner"]))
    assert not torch.allclose(net.predict(changed), out)


def test_bad_input_names_the_key():
    cfg = tiny_cfg()
    net = BCPolicyNet(cfg)
    batch = make_batch(cfg)
    bad = dict(batch, frames=dict(batch["frames"], corner=batch["frames"]["corner"].float()))
    with pytest.raises(ValueError, match=r"frames'\]\['corner'\].*uint8"):
        net(bad)
    with pytest.raises(ValueError, match="2 camera"):
        net(dict(batch, frames={"corner": batch["frames"]["corner"]}))
    with pytest.raises(ValueError, match=r"batch\['text'\] must be \(B, 12\)"):
        net(dict(batch, text=batch["text"][:, :5]))
    with pytest.raises(ValueError, match="action_is_pad"):
        net({k: v for k, v in batch.items() if k != "action_is_pad"})


def test_overfits_one_batch():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    net = BCPolicyNet(cfg)
    batch = make_batch(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.0)
    losses = []
    for _ in range(150):
        loss, _ = net(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] * 10 <= losses[0], (losses[0], losses[-1])
    net.eval()
    pred = net.predict({k: v for k, v in batch.items() if k != "action"})
    assert (pred - batch["action"]).pow(2).mean() < 0.1 * batch["action"].pow(2).mean()


def test_padded_steps_are_excluded_from_loss():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    net = BCPolicyNet(cfg)
    batch = make_batch(cfg)
    pad = torch.zeros(B, cfg.chunk, dtype=torch.bool)
    pad[0, 3:] = True
    pad[2, 1:] = True
    batch["action_is_pad"] = pad
    loss1, m1 = net(batch)
    changed = batch["action"].clone()
    changed[pad] = float("nan")  # padding content must not matter at all, not even NaN
    loss2, _ = net(dict(batch, action=changed))
    torch.testing.assert_close(loss1, loss2)
    loss2.backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    assert m1["valid_steps"] == int((~pad).sum())
    changed = batch["action"].clone()
    changed[1, 0] += 1.0
    assert not torch.allclose(net(dict(batch, action=changed))[0], loss1)


def test_small_preset_builds_at_64px():
    cfg = dataclasses.replace(BC_PRESETS["small"], cameras=2, text_dim=12)
    net = BCPolicyNet(cfg)
    n = sum(p.numel() for p in net.parameters())
    assert n < 2_000_000, n
    batch = make_batch(cfg)
    assert net.predict(batch).shape == (B, cfg.chunk, cfg.action_dim)
