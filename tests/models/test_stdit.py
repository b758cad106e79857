"""STDiT backbone: shapes, identity at init, overfitting, block composition, Open-Sora import."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from vidman.models.stdit import PRESETS, STDiT, STDiTConfig, load_opensora_checkpoint, stdit_config


@pytest.fixture(autouse=True)
def _one_thread():
    """The CI box has 2 shared cores; one intra-op thread is faster under contention."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _inputs(cfg: STDiTConfig, B: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, cfg.input_channels, *cfg.input_size, generator=g)
    t = torch.randint(0, 1000, (B,), generator=g)
    y = torch.randn(B, cfg.model_max_length, cfg.caption_channels, generator=g)
    return x, t, y


def _randomize_zero_init(model: STDiT, seed: int = 1) -> STDiT:
    """Give the zero-initialised layers random weights so outputs are non-trivial."""
    g = torch.Generator().manual_seed(seed)
    lins = [model.final_layer.linear] + [b.cross_attn.proj for b in model.blocks] + [b.attn_temp.proj for b in model.blocks]
    with torch.no_grad():
        for lin in lins:
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 0.05)
            lin.bias.copy_(torch.randn(lin.bias.shape, generator=g) * 0.05)
    return model


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_shapes_forward_backward(preset):
    cfg = stdit_config(preset)
    model = _randomize_zero_init(STDiT(cfg))
    x, t, y = _inputs(cfg)
    out = model(x, t, y, y_mask=torch.ones(2, cfg.model_max_length, dtype=torch.bool))
    assert out.shape == (2, cfg.in_channels, *cfg.input_size)
    out.square().mean().backward()
    assert model.x_embedder.proj.weight.grad is not None
    assert model.blocks[0].attn.qkv.weight.grad.abs().sum() > 0
    assert model.y_embedder.y_proj.fc1.weight.grad.abs().sum() > 0


def test_learn_sigma_doubles_output_and_grad_checkpointing_matches():
    cfg = stdit_config("tiny", learn_sigma=True, depth=2, dropout=0.0, class_dropout_prob=0.0)
    model = _randomize_zero_init(STDiT(cfg))
    x, t, y = _inputs(cfg)
    out = model(x, t, y)
    assert out.shape[1] == 2 * cfg.in_channels
    ckpt = copy.deepcopy(model)
    ckpt.config = stdit_config("tiny", learn_sigma=True, depth=2, dropout=0.0, class_dropout_prob=0.0, grad_checkpointing=True)
    out.sum().backward()
    ckpt(x, t, y).sum().backward()
    for (n, p), (_, q) in zip(model.named_parameters(), ckpt.named_parameters()):
        torch.testing.assert_close(p.grad, q.grad, msg=n)


def _hand_count(C_lat, H, depth, D, L, patch, mlp_ratio, learn_sigma):
    P = patch[0] * patch[1] * patch[2]
    M = int(H * mlp_ratio)
    lin = lambda i, o: i * o + o  # noqa: E731
    n = 2 * C_lat * P * H + H  # x_embedder (2C inputs)
    n += lin(256, H) + lin(H, H)  # t_embedder
    n += lin(H, 6 * H)  # t_block
    n += L * D + lin(D, H) + lin(H, H)  # y_embedder
    per_block = 6 * H + 2 * (lin(H, 3 * H) + lin(H, H)) + lin(H, H) + lin(H, 2 * H) + lin(H, H) + lin(H, M) + lin(M, H)
    n += depth * per_block
    n += 2 * H + lin(H, P * C_lat * (2 if learn_sigma else 1))  # final layer
    return n


def test_paper_preset_constructs_with_expected_parameter_count():
    cfg = stdit_config("paper")
    assert (cfg.depth, cfg.hidden_size, cfg.num_heads, cfg.patch_size) == (12, 1152, 16, (1, 2, 2))
    assert cfg.input_size == (4, 32, 32) and (cfg.caption_channels, cfg.model_max_length) == (4096, 120)
    with torch.device("meta"):
        model = STDiT(cfg)
    n = sum(p.numel() for p in model.parameters())
    expected = _hand_count(4, 1152, 12, 4096, 120, (1, 2, 2), 4.0, False)
    assert abs(n - expected) / expected < 0.05, (n, expected)
    assert 300e6 < n < 370e6


def test_config_validation_names_bad_value():
    with pytest.raises(ValueError, match="num_heads=7"):
        STDiTConfig(hidden_size=128, num_heads=7)
    with pytest.raises(ValueError, match="not divisible by patch_size"):
        STDiTConfig(input_size=(4, 7, 8))
    with pytest.raises(ValueError, match="unknown STDiT preset"):
        stdit_config("huge")
    model = STDiT(PRESETS["tiny"])
    x, t, y = _inputs(model.config)
    with pytest.raises(ValueError, match="input x must be"):
        model(x[:, :4], t, y)
    with pytest.raises(ValueError, match="caption y must be"):
        model(x, t, y[..., :10])


def test_fresh_model_outputs_exactly_zero():
    cfg = stdit_config("tiny")
    model = STDiT(cfg).train()
    x, t, y = _inputs(cfg, B=3)
    out = model(x, t, y)
    assert torch.equal(out, torch.zeros_like(out))


def test_overfits_one_batch():
    torch.manual_seed(0)
    cfg = stdit_config("tiny", dropout=0.0, class_dropout_prob=0.0, hidden_size=64, depth=2)
    model = STDiT(cfg).train()
    x, t, y = _inputs(cfg, B=4)
    eps = torch.randn(4, cfg.in_channels, *cfg.input_size, generator=torch.Generator().manual_seed(5))
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    losses = []
    for _ in range(150):
        loss = (model(x, t, y) - eps).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_prepare_block_final_equals_forward():
    cfg = stdit_config("tiny", depth=3)
    model = _randomize_zero_init(STDiT(cfg)).eval()
    x, t, y = _inputs(cfg)
    ref = model(x, t, y)
    state = model.prepare(x, t, y)
    tokens = state.tokens
    for i in range(cfg.depth):
        tokens = model.block(i, tokens, state)
        assert tokens.shape == state.tokens.shape
    assert torch.equal(model.final(tokens, state), ref)


def test_caption_drop_uses_null_embedding():
    cfg = stdit_config("tiny", model_max_length=3)
    model = _randomize_zero_init(STDiT(cfg)).eval()
    x, t, y = _inputs(cfg)
    y2 = torch.randn_like(y)
    drop = torch.tensor([True, False])
    a, b = model(x, t, y, drop_caption=drop), model(x, t, y2, drop_caption=drop)
    null = model.y_embedder.y_embedding.detach()[None].expand(2, -1, -1)
    c = model(x, t, null, drop_caption=torch.tensor([False, False]))
    torch.testing.assert_close(a[0], b[0])  # dropped sample: caption ignored
    torch.testing.assert_close(a[0], c[0])  # ... replaced by y_embedding
    assert not torch.allclose(a[1], b[1])  # kept sample: caption used
    # caption dropout is drawn in training when drop_caption is None
    always = STDiT(stdit_config("tiny", model_max_length=3, class_dropout_prob=0.999, dropout=0.0)).train()
    always.load_state_dict(model.state_dict())
    torch.testing.assert_close(always(x, t, y), always(x, t, y2))


@pytest.mark.parametrize("masked", [False, True])
def test_bf16_cpu_attention_matches_the_fp32_kernel_to_bf16_rounding(masked):
    import torch.nn.functional as F

    from vidman.models.stdit import attention

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 2, n, 16, generator=g) for n in (5, 7, 7))
    mask = torch.rand(3, 1, 1, 7, generator=g) > 0.4 if masked else None
    if masked:
        mask[..., 0] = True  # every row keeps a key
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    leaves = [t.bfloat16().requires_grad_() for t in (q, k, v)]
    out = attention(*leaves, attn_mask=mask)
    assert out.dtype == torch.bfloat16 and out.shape == ref.shape
    torch.testing.assert_close(out.float(), ref, atol=3e-2, rtol=3e-2)
    out.float().sum().backward()
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in leaves)
    if masked:  # a masked key gets no gradient
        assert (leaves[1].grad.float().abs().sum((1, 3)) * ~mask[:, 0, 0]).max() == 0


def test_y_mask_restricts_cross_attention():
    cfg = stdit_config("tiny", model_max_length=4)
    model = _randomize_zero_init(STDiT(cfg)).eval()
    x, t, y = _inputs(cfg)
    mask = torch.tensor([[True, True, False, False]] * 2)
    y2 = y.clone()
    y2[:, 2:] = torch.randn(2, 2, cfg.caption_channels)
    torch.testing.assert_close(model(x, t, y, y_mask=mask), model(x, t, y2, y_mask=mask))
    assert not torch.allclose(model(x, t, y), model(x, t, y2))
    with pytest.raises(ValueError, match="no caption token"):
        model(x, t, y, y_mask=torch.zeros(2, 4, dtype=torch.bool))


GOLDEN = [0.3203, -0.6315, 0.4231]  # seeded tiny model, recorded once; update only on purpose


def test_golden_output_regression():
    torch.manual_seed(1234)
    cfg = stdit_config("tiny", depth=2)
    model = _randomize_zero_init(STDiT(cfg), seed=7).eval()
    x, t, y = _inputs(cfg, B=1, seed=3)
    out = model(x, t, y)
    got = [round(v, 4) for v in out.flatten()[::512].tolist()] + [round(out.abs().mean().item(), 4)]
    assert got == pytest.approx(GOLDEN, abs=2e-4)


# ---- Open-Sora checkpoint import ---------------------------------------------------------------


def _opensora_state_dict(H=64, C=4, D=32, L=6, depth=28, patch=(1, 2, 2), out=8, seed=0):
    """A synthetic state dict in STDiT-XL/2's key format (pred_sigma: 8 out channels), by hand."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g) * 0.05  # noqa: E731
    P = patch[0] * patch[1] * patch[2]
    sd = {
        "pos_embed": r(1, 16, H),
        "pos_embed_temporal": r(1, 4, H),
        "x_embedder.proj.weight": r(H, C, *patch),
        "x_embedder.proj.bias": r(H),
        "t_embedder.mlp.0.weight": r(H, 256),
        "t_embedder.mlp.0.bias": r(H),
        "t_embedder.mlp.2.weight": r(H, H),
        "t_embedder.mlp.2.bias": r(H),
        "t_block.1.weight": r(6 * H, H),
        "t_block.1.bias": r(6 * H),
        "y_embedder.y_embedding": r(L, D),
        "y_embedder.y_proj.fc1.weight": r(H, D),
        "y_embedder.y_proj.fc1.bias": r(H),
        "y_embedder.y_proj.fc2.weight": r(H, H),
        "y_embedder.y_proj.fc2.bias": r(H),
        "final_layer.scale_shift_table": r(2, H),
        "final_layer.linear.weight": r(P * out, H),
        "final_layer.linear.bias": r(P * out),
    }
    for i in range(depth):
        b = f"blocks.{i}."
        sd[b + "scale_shift_table"] = r(6, H)
        for a in ("attn", "attn_temp"):
            sd[b + a + ".qkv.weight"], sd[b + a + ".qkv.bias"] = r(3 * H, H), r(3 * H)
            sd[b + a + ".proj.weight"], sd[b + a + ".proj.bias"] = r(H, H), r(H)
        sd[b + "cross_attn.q_linear.weight"], sd[b + "cross_attn.q_linear.bias"] = r(H, H), r(H)
        sd[b + "cross_attn.kv_linear.weight"], sd[b + "cross_attn.kv_linear.bias"] = r(2 * H, H), r(2 * H)
        sd[b + "cross_attn.proj.weight"], sd[b + "cross_attn.proj.bias"] = r(H, H), r(H)
        sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"] = r(4 * H, H), r(4 * H)
        sd[b + "mlp.fc2.weight"], sd[b + "mlp.fc2.bias"] = r(H, 4 * H), r(H)
    return sd


_CKPT_CFG = dict(in_channels=4, input_size=(4, 8, 8), hidden_size=64, depth=3, num_heads=4,
                 caption_channels=32, model_max_length=6)


@pytest.mark.parametrize("fmt", ["pth", "safetensors"])
def test_load_opensora_checkpoint(tmp_path, fmt):
    sd = _opensora_state_dict()
    if fmt == "pth":
        path = tmp_path / "OpenSora-v1-HQ-16x256x256.pth"
        torch.save({"ema": sd, "step": torch.tensor(5)}, path)
    else:
        from safetensors.torch import save_file

        path = tmp_path / "model.safetensors"
        save_file(sd, str(path))
    model = STDiT(STDiTConfig(**_CKPT_CFG)).eval()
    report = load_opensora_checkpoint(model, path)
    assert set(report.adapted) == {"x_embedder.proj.weight", "final_layer.linear.weight", "final_layer.linear.bias"}
    assert "pos_embed" in report.dropped and "blocks.27.mlp.fc2.bias" in report.dropped
    assert "blocks.3.attn.qkv.weight" in report.dropped and not report.missing
    own = model.state_dict()
    torch.testing.assert_close(own["blocks.2.cross_attn.kv_linear.weight"], sd["blocks.2.cross_attn.kv_linear.weight"])
    torch.testing.assert_close(own["y_embedder.y_embedding"], sd["y_embedder.y_embedding"])
    w = own["x_embedder.proj.weight"]
    torch.testing.assert_close(w[:, :4], sd["x_embedder.proj.weight"])
    assert torch.equal(w[:, 4:], torch.zeros_like(w[:, 4:]))

    # reference: the original Open-Sora net (C input channels, learned sigma) on the noisy half only
    ref = STDiT(STDiTConfig(**_CKPT_CFG, learn_sigma=True)).eval()
    ref.x_embedder.proj = nn.Conv3d(4, 64, kernel_size=(1, 2, 2), stride=(1, 2, 2))
    ref_sd = {k: v for k, v in sd.items() if k in ref.state_dict()}
    ref.load_state_dict(ref_sd, strict=True)
    x, t, y = _inputs(model.config)
    x[:, 4:] = 0  # no history
    torch.testing.assert_close(model(x, t, y), ref(x[:, :4], t, y)[:, :4], rtol=1e-5, atol=1e-5)


def test_load_opensora_checkpoint_errors():
    sd = _opensora_state_dict(depth=3)
    model = STDiT(STDiTConfig(**{**_CKPT_CFG, "model_max_length": 5}))
    with pytest.raises(ValueError, match=r"y_embedder.y_embedding.*\(6, 32\).*\(5, 32\)"):
        load_opensora_checkpoint(model, {"model": sd})
    model = STDiT(STDiTConfig(**_CKPT_CFG))
    sd.pop("blocks.1.mlp.fc1.weight")
    with pytest.raises(ValueError, match="missing.*blocks.1.mlp.fc1.weight"):
        load_opensora_checkpoint(model, sd)
    report = load_opensora_checkpoint(model, sd, strict=False)
    assert report.missing == ["blocks.1.mlp.fc1.weight"]


class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('pwned')",)


def test_a_malicious_opensora_pth_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "OpenSora-v1-HQ-16x256x256.pth"
    torch.save({"ema": _opensora_state_dict(depth=3), "hook": _Evil(marker)}, path)
    with pytest.raises(ValueError, match="not a plain tensor checkpoint"):
        load_opensora_checkpoint(STDiT(STDiTConfig(**_CKPT_CFG)), path)
    assert not marker.exists()
