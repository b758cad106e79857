import copy

import pytest
import torch
from einops import rearrange

from vidman.models.action_head import ActionHeadConfig
from vidman.models.adapter import AdapterConfig, GatedSelfAttentionAdapter
from vidman.models.stdit import modulate
from vidman.models.vidman import PolicyConfig, VidManNet, block_with_extra_tokens
from vidman.training.trainer import TrainConfig, train

from tests.helpers.tiny import tiny_world


def policy_cfg(**kw):
    world = tiny_world()
    world.window.wrist_cameras = ("wrist",)
    head = ActionHeadConfig(action_dim=3, chunk=4, cond_dim=32, hidden=32, depth=1, heads=2, dropout=0.0)
    return PolicyConfig(world=world, state_dim=2, action_dim=3, image_size=16, head=head,
                        adapter=AdapterConfig(hidden_size=32, num_heads=2, dropout=0.0, gate_init=kw.pop("gate_init", 0.0)), **kw)


def make_batch(b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"video": torch.randn(b, 4, 4, 4, 4, generator=g), "video_is_pad": torch.zeros(b, 4, dtype=torch.bool),
            "text": torch.randn(b, 1, 8, generator=g), "text_mask": torch.ones(b, 1, dtype=torch.bool),
            "wrist": torch.randn(b, 1, 4, 4, 4, generator=g), "state": torch.randn(b, 2, generator=g),
            "action": torch.rand(b, 4, 3, generator=g) * 2 - 1, "action_is_pad": torch.zeros(b, 4, dtype=torch.bool)}


class Source:
    def __init__(self, batch):
        self.b = batch

    def __len__(self):
        return self.b["video"].shape[0]

    def batch(self, idx):
        return {k: v[torch.as_tensor(idx)] for k, v in self.b.items()}


def test_closed_gates_leave_tokens_and_backbone_untouched():
    torch.manual_seed(0)
    ad = GatedSelfAttentionAdapter(AdapterConfig(hidden_size=32, num_heads=2, gate_init=0.0))
    q, ctx = torch.randn(2, 4, 32), torch.randn(2, 10, 32)
    assert torch.equal(ad(q, ctx), q)
    opened = GatedSelfAttentionAdapter(AdapterConfig(hidden_size=32, num_heads=2, gate_init=6.0))
    assert not torch.allclose(opened(q, ctx), q)

    net = VidManNet(policy_cfg()).eval()
    b = make_batch()
    stage1 = copy.deepcopy(net.world.net)
    x = net.backbone_input(b["video"], torch.Generator().manual_seed(0))
    k = torch.full((4,), net.cfg.k)
    nodrop = torch.zeros(4, dtype=torch.bool)
    # record the block outputs inside the policy's pass
    seen = []
    hooks = [blk.register_forward_hook(lambda m, i, o: seen.append(o.detach().clone())) for blk in net.world.net.blocks]
    torch.manual_seed(5)
    net.action_tokens(b, torch.Generator().manual_seed(0))
    for h in hooks:
        h.remove()
    st = stage1.prepare(x, k, b["text"], b["text_mask"], nodrop)
    tok = st.tokens
    for i, out in enumerate(seen):
        tok = stage1.block(i, tok, st)
        assert torch.equal(tok, out), f"block {i} differs from stage 1"


def test_freeze_backbone_changes_only_adapters_and_head(tmp_path):
    torch.manual_seed(0)
    net = VidManNet(policy_cfg(freeze_backbone=True))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    train(net, Source(make_batch()), TrainConfig(steps=3, batch_size=4, lr=1e-2, progress=False, ema_decay=0), tmp_path,
          params=net.trainable_parameters())
    after = net.state_dict()
    for k in before:
        same = torch.equal(before[k], after[k])
        if k.startswith("world.net."):
            assert same, f"frozen backbone parameter changed: {k}"
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert any(k.startswith("adapters.") for k in changed) and any(k.startswith("head.") for k in changed)


def test_one_batch_overfits():
    torch.manual_seed(0)
    net = VidManNet(policy_cfg(gate_init=6.0))
    b = make_batch(b=2)
    opt = torch.optim.AdamW([p for _, p in net.trainable_parameters()], lr=3e-3)
    losses = []
    for i in range(250):
        torch.manual_seed(i % 4)  # a fixed set of (noise, k) draws: the same batch seen repeatedly
        loss, _ = net(b)
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(loss.item())
    assert sum(losses[-10:]) / 10 < sum(losses[:10]) / 10 / 10


@pytest.mark.parametrize("kw", [dict(variant="adapter"), dict(variant="no_adapter"), dict(variant="cotrain"),
                                dict(future_input="zeros"), dict(future_input="clean"), dict(freeze_backbone=True)])
def test_every_variant_trains_a_step(kw):
    torch.manual_seed(0)
    net = VidManNet(policy_cfg(gate_init=6.0, **kw))
    loss, metrics = net(make_batch())
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for _, p in net.trainable_parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    if kw.get("variant") == "cotrain":
        assert "video_loss" in metrics
    with torch.no_grad():
        act = net.eval().sample_actions(make_batch(b=2), generator=torch.Generator().manual_seed(0))
    assert act.shape == (2, 4, 3)


def _block_forward_before_the_move(blk, x, y, t_mod, y_mask, T, S, tpe=None, extra=None):
    """``STDiTBlock.forward`` as it was when the "no_adapter" extra tokens ran inside the backbone:
    the reference both the plain block and ``block_with_extra_tokens`` must reproduce bit for bit."""
    B, N, C = x.shape
    shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = (blk.scale_shift_table[None] + t_mod.reshape(B, 6, C)).chunk(6, dim=1)
    x_m = modulate(blk.norm1(x), shift_msa, scale_msa)
    q, k, v = blk.attn.qkv_heads(rearrange(x_m, "b (t s) c -> (b t) s c", t=T, s=S))
    x_s = rearrange(blk.attn.attend(q, k, v), "(b t) s c -> b (t s) c", t=T)
    if extra is not None:
        qe, ke, ve = blk.attn.qkv_heads(modulate(blk.norm1(extra), shift_msa, scale_msa))
        k_all = torch.cat([ke, rearrange(k, "(b t) h s d -> b h (t s) d", t=T)], dim=2)
        v_all = torch.cat([ve, rearrange(v, "(b t) h s d -> b h (t s) d", t=T)], dim=2)
        extra = extra + gate_msa * blk.attn.attend(qe, k_all, v_all)
    x = x + gate_msa * x_s
    x_t = rearrange(x, "b (t s) c -> (b s) t c", t=T, s=S)
    if tpe is not None:
        x_t = x_t + tpe[None]
    x = x + gate_msa * rearrange(blk.attn_temp(x_t), "(b s) t c -> b (t s) c", s=S)
    n_obs = x.shape[1]
    if extra is not None:
        x = torch.cat([x, extra], dim=1)
    x = x + blk.cross_attn(x, y, y_mask)
    x = x + gate_mlp * blk.mlp(modulate(blk.norm2(x), shift_mlp, scale_mlp))
    return (x[:, :n_obs], x[:, n_obs:]) if extra is not None else (x, None)


@pytest.mark.parametrize("variant", ["adapter", "no_adapter"])
def test_action_tokens_are_bit_identical_to_the_backbone_with_extra_tokens_inside(variant):
    """The no_adapter ablation left STDiTBlock for ``block_with_extra_tokens``: both variants give the
    action tokens of the old block forward exactly, and the observation stream is the plain block's."""
    torch.manual_seed(0)
    net = VidManNet(policy_cfg(variant=variant, gate_init=1.0)).eval()
    with torch.no_grad():
        for p in net.parameters():  # non-zero everywhere, so every path shows
            p.add_(torch.randn_like(p) * 0.05)
    b, world = make_batch(), net.world.net
    with torch.no_grad():
        got = net.action_tokens(b, torch.Generator().manual_seed(1))
        k = torch.full((4,), net.cfg.k)
        st = world.prepare(net.backbone_input(b["video"], torch.Generator().manual_seed(1)), k, b["text"], b["text_mask"],
                           drop_caption=torch.zeros(4, dtype=torch.bool))
        q, ctx, tok = net.action_queries.expand(4, -1, -1), net.context_tokens(b), st.tokens
        extra = torch.cat([q, ctx], dim=1)
        for i, blk in enumerate(world.blocks):
            inputs = world.block_inputs(i, st)
            plain = world.block(i, tok, st)
            ref_tok, _ = _block_forward_before_the_move(blk, tok, *inputs)
            assert torch.equal(plain, ref_tok)
            if variant == "no_adapter":
                new_tok, new_extra = block_with_extra_tokens(blk, tok, extra, *inputs)
                ref_tok, extra_ref = _block_forward_before_the_move(blk, tok, *inputs, extra=extra)
                assert torch.equal(new_tok, ref_tok) and torch.equal(new_extra, extra_ref)
                torch.testing.assert_close(new_tok, plain, rtol=0, atol=1e-6)  # the stream never sees them
                tok, extra = new_tok, new_extra
            else:
                q = net.adapters[i](q, torch.cat([plain, ctx], dim=1))
                tok = plain
        want = extra[:, : q.shape[1]] if variant == "no_adapter" else q
    assert torch.equal(got, want)
    if variant == "no_adapter":  # the extra tokens read the observation: another video changes them
        with torch.no_grad():
            other = net.action_tokens({**b, "video": b["video"] + 1.0}, torch.Generator().manual_seed(1))
        assert not torch.allclose(other, got)


def test_bad_config_values_raise():
    with pytest.raises(ValueError, match="variant"):
        policy_cfg(variant="lora")
    with pytest.raises(ValueError, match="future_input"):
        policy_cfg(future_input="ones")


def _preset_net(gate_init=None, variant="adapter"):
    """The tiny preset's stage-2 network exactly as ``finetune`` builds it (64 px, 8x8x4 latents, MiniLM)."""
    from vidman.config import WindowConfig
    from vidman.training.presets import run_preset
    from vidman.training.configs import Stage2Config
    from vidman.training.stages import stage2_policy_config, world_config_for

    p = run_preset("tiny")
    wcfg = world_config_for(WindowConfig(cameras=("corner",), wrist_cameras=("gripperPOV",)), p, (4, 8, 8), (1, 384))
    torch.manual_seed(0)
    cfg = Stage2Config.resolve("tiny", gate_init=gate_init, variant=variant)  # None: the preset's gate
    return VidManNet(stage2_policy_config(p, cfg, wcfg, state_dim=4, action_dim=4, image_size=64))


def _preset_batch(net, b=6):
    g = torch.Generator().manual_seed(1)
    s, w = net.cfg.world.stdit, net.cfg.world.window
    c, (t, h, wd) = s.in_channels, s.input_size
    return {"video": torch.randn(b, c, t, h, wd, generator=g), "video_is_pad": torch.zeros(b, t, dtype=torch.bool),
            "text": torch.randn(b, 1, 384, generator=g), "text_mask": torch.ones(b, 1, dtype=torch.bool),
            "wrist": torch.randn(b, 1, c, h, wd, generator=g), "state": torch.randn(b, 4, generator=g),
            "action": torch.rand(b, w.chunk, 4, generator=g) * 2 - 1,
            "action_is_pad": torch.zeros(b, w.chunk, dtype=torch.bool)}


def _as_if_pretrained(net):
    """Give the backbone's zero-initialised projections (Open-Sora's cross_attn.proj, attn_temp.proj)
    the non-zero weights a stage-1 run leaves them with: stage 2 starts from a trained backbone."""
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for blk in net.world.net.blocks:
            for lin in (blk.cross_attn.proj, blk.attn_temp.proj):
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 0.02)
    return net


def _zero_grad_observation_params(net) -> list[str]:
    batch = _preset_batch(net)
    net.train()
    torch.manual_seed(0)
    loss, _ = net(batch)
    loss.backward()
    # the observation side: everything that only matters through what the policy sees
    obs = [(n, p) for n, p in net.named_parameters()
           if n.startswith(("world.net.x_embedder", "world.net.blocks", "proprio_embed", "wrist_embed", "wrist_pos",
                            "adapters")) and p.requires_grad]
    assert len(obs) > 50
    # with one pooled caption token the cross-attention's queries are never used (softmax over one key)
    obs = [(n, p) for n, p in obs if "cross_attn.q_linear" not in n]
    return [n for n, p in obs if p.grad is None or not bool(p.grad.abs().sum() > 0)]


def test_preset_stage2_learns_from_observations_at_step_0():
    """The tiny preset's defaults (open adapter gates, proprio token in the head) give every
    observation-side parameter a gradient on the first step: the policy is not blind at init."""
    net = _as_if_pretrained(_preset_net())
    assert net.cfg.adapter.gate_init == 6.0 and net.cfg.head.state_dim == 4 and net.cfg.adapter.dropout == 0.0
    dead = _zero_grad_observation_params(net)
    assert dead == [], f"observation-side parameters with zero gradient at step 0: {dead[:10]}"


def test_closed_gates_starve_the_observation_path():
    """The Flamingo ablation (--gate-init 0): the action tokens are the same for every sample, so the
    backbone, wrist embedder and adapters' attention get exactly zero gradient at step 0 (issue #15)."""
    dead = _zero_grad_observation_params(_as_if_pretrained(_preset_net(gate_init=0.0)))
    assert any(n.startswith("world.net.blocks") for n in dead)
    assert any(n.startswith("wrist_embed") for n in dead)


def test_head_reads_proprioception_directly():
    net = _preset_net().eval()
    batch = _preset_batch(net)
    cond = torch.zeros(6, net.cfg.world.window.chunk, net.cfg.world.stdit.hidden_size)
    k = torch.full((6,), 50)
    x = torch.zeros(6, net.cfg.world.window.chunk, 4)
    with torch.no_grad():
        a = net.head.denoiser(x, k, cond, state=batch["state"])
        b = net.head.denoiser(x, k, cond, state=batch["state"] + 1.0)
    assert not torch.allclose(a, b)  # same action tokens, other proprio: other prediction
    with pytest.raises(ValueError, match="proprioception"):
        net.head.denoiser(x, k, cond)


def test_the_stage2_training_forward_traces_as_one_graph():
    """``--compile`` gets the whole stage-2 loss in one graph: no host sync (``int(mask.sum())``,
    ``float(loss)``) or data-dependent branch breaks it, as the trainer runs it (bf16 autocast on CPU)."""
    net = _preset_net()
    batch = _preset_batch(net, b=4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        explained = torch._dynamo.explain(net)(batch)
    assert explained.graph_break_count == 0, [r.reason for r in explained.break_reasons]
    assert explained.graph_count == 1
