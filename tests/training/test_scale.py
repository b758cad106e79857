"""The paper preset's scale switches on a CPU: bf16 autocast over fp32 state, activation
checkpointing, torch.compile, gradient accumulation, and FSDP's wrap policy (FSDP itself, on 2 gloo
processes: tests/training/test_distributed.py)."""
import dataclasses
import json

import pytest
import torch

from tests.helpers.tiny import tiny_world
from tests.helpers.toy import RecordingSource, Toy
from vidman.models.world_model import VideoWorldModel
from vidman.runs import latest_checkpoint
from vidman.training.ema import EMA
from vidman.training.trainer import TrainConfig, train


def _world_batch(cfg, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = cfg.window.num_frames
    return {"video": torch.randn(b, 4, t, 4, 4, generator=g), "video_is_pad": torch.zeros(b, t, dtype=torch.bool),
            "text": torch.randn(b, 1, 8, generator=g), "text_mask": torch.ones(b, 1, dtype=torch.bool)}


def test_bf16_autocast_keeps_fp32_master_weights_optimizer_and_ema(tmp_path):
    """mixed_precision="bf16": the matmuls run in bf16, while the weights, their gradients, AdamW's
    moments and the EMA stay fp32 (and are saved so)."""
    model, seen = Toy(), []
    model.net[0].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    train(model, RecordingSource(), TrainConfig(steps=2, batch_size=4, lr=1e-2, progress=False, mixed_precision="bf16"),
          tmp_path)
    assert seen and set(seen) == {torch.bfloat16}
    assert all(p.dtype == torch.float32 for p in model.parameters())
    ckpt = latest_checkpoint(tmp_path)
    from vidman.runs import load_checkpoint

    loaded = load_checkpoint(ckpt)
    assert all(v.dtype == torch.float32 for v in loaded["model"].values())
    assert all(v.dtype == torch.float32 for v in loaded["ema"].values())
    moments = [s[k] for s in loaded["optimizer"]["state"].values() for k in ("exp_avg", "exp_avg_sq")]
    assert moments and all(m.dtype == torch.float32 for m in moments)
    assert json.loads((ckpt / "state.json").read_text())["mixed_precision"] == "bf16"
    assert EMA({"w": torch.zeros(2, dtype=torch.bfloat16)}, 0.9).shadow["w"].dtype == torch.float32


def test_activation_checkpointing_per_block_gives_identical_gradients():
    """STDiTConfig.grad_checkpointing recomputes each block in backward (dropout's RNG replayed):
    the loss and every gradient equal the stored-activation run's exactly."""
    base = tiny_world()
    base = dataclasses.replace(base, stdit=dataclasses.replace(base.stdit, dropout=0.1))
    grads = []
    for ckpt in (False, True):
        cfg = dataclasses.replace(base, stdit=dataclasses.replace(base.stdit, grad_checkpointing=ckpt))
        torch.manual_seed(0)
        model = VideoWorldModel(cfg).train()
        torch.manual_seed(1)
        loss, _ = model(_world_batch(cfg))
        loss.backward()
        grads.append((loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (l0, g0), (l1, g1) = grads
    assert torch.equal(l0, l1) and g0.keys() == g1.keys() and len(g0) > 10
    assert all(torch.equal(g0[k], g1[k]) for k in g0), [k for k in g0 if not torch.equal(g0[k], g1[k])]


def test_the_paper_preset_checkpoints_every_block():
    from vidman.training.presets import run_preset

    assert run_preset("paper").stdit_overrides["grad_checkpointing"] is True


@pytest.mark.slow
def test_torch_compile_trains_to_the_same_losses(tmp_path, monkeypatch):
    """TrainConfig.compile: the compiled model's losses equal eager's to 1e-5 (CPU inductor). Inductor
    draws dropout masks from its own RNG; ``fallback_random`` makes it use eager's, so that the
    comparison is of the same masks (without it the masks, and the losses, differ by a few %)."""
    import torch._inductor.config

    monkeypatch.setattr(torch._inductor.config, "fallback_random", True)
    losses = {}
    for compiled in (False, True):
        run = tmp_path / str(compiled)
        cfg = TrainConfig(steps=4, batch_size=8, lr=1e-2, log_every=1, progress=False, mixed_precision="no", compile=compiled)
        train(Toy(), RecordingSource(), cfg, run)
        losses[compiled] = [json.loads(ln)["loss"] for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert losses[True] == pytest.approx(losses[False], rel=1e-5, abs=1e-6)


def test_gradient_accumulation_reaches_the_global_batch_on_one_process(tmp_path):
    """batch_size is the global batch: 1 process x 4 micro-batches of 2 trains on the same 8 samples
    per step as 1 x 8, and its loss is their mean."""
    a, b = RecordingSource(), RecordingSource()
    cfg = dict(steps=3, batch_size=8, lr=1e-2, log_every=1, progress=False, mixed_precision="no")
    train(Toy(), a, TrainConfig(**cfg), tmp_path / "a")
    train(Toy(), b, TrainConfig(**cfg, grad_accum=4), tmp_path / "b")
    assert [len(x) for x in b.seen] == [2] * 12
    for step in range(3):
        assert sum(b.seen[4 * step:4 * step + 4], []) == a.seen[step]


def test_a_run_recorded_before_compile_existed_resumes(tmp_path):
    """A train config without the ``compile`` field (older run.json / state.json) is its default."""
    from vidman.training.trainer import schedule_conflicts

    cfg = TrainConfig(steps=10)
    before = {k: v for k, v in json.loads(json.dumps(cfg.__dict__)).items() if k != "compile"}
    assert schedule_conflicts(before, cfg, 5) == []
    assert schedule_conflicts(before, dataclasses.replace(cfg, compile=True), 5)  # a real change is refused


def test_fsdp_shards_every_stdit_block_and_adapter_as_a_unit():
    """The wrap policy: each STDiT block of the backbone and each stage-2 adapter is a unit of its own;
    everything else (embedders, final layer, action head) stays in the root unit."""
    from tests.helpers.tiny import tiny_policy
    from vidman.models.adapter import GatedSelfAttentionAdapter
    from vidman.models.stdit import STDiTBlock
    from vidman.training.fsdp import fsdp_units

    net = tiny_policy().net
    units = fsdp_units(net)
    blocks = [m for m in units if isinstance(m, STDiTBlock)]
    assert len(blocks) == net.cfg.world.stdit.depth == 2 and blocks == list(net.world.net.blocks)
    assert [m for m in units if isinstance(m, GatedSelfAttentionAdapter)] == list(net.adapters)
    assert len(units) == 4 and fsdp_units(Toy()) == []  # a model without blocks is one root unit


def test_fsdp_in_one_process_trains_exactly_as_without(tmp_path):
    """TrainConfig.fsdp with one process has nothing to shard over: the run equals an unsharded one."""
    losses, weights = [], []
    for fsdp in (False, True):
        model = Toy()
        train(model, RecordingSource(), TrainConfig(steps=3, batch_size=8, lr=1e-2, log_every=1, progress=False,
                                                    mixed_precision="no", fsdp=fsdp), tmp_path / str(fsdp))
        losses.append([json.loads(ln)["loss"] for ln in (tmp_path / str(fsdp) / "metrics.jsonl").read_text().splitlines()])
        weights.append(model.state_dict())
    assert losses[0] == losses[1] and all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_resuming_across_fsdp_processes_or_precision_says_why_it_is_not_bit_identical():
    from vidman.training.trainer import _not_bit_identical

    same = {"processes": 2, "mixed_precision": "bf16", "fsdp": True}
    assert _not_bit_identical(same, 2, "bf16", "auto", True) == []
    assert _not_bit_identical({"processes": 2, "mixed_precision": "bf16"}, 2, "bf16", "auto", False) == []  # pre-FSDP state.json
    (why,) = _not_bit_identical(same, 2, "bf16", "auto", False)
    assert "with FSDP, this run is not sharded" in why
    assert len(_not_bit_identical(same, 1, "no", "auto", False)) == 3
