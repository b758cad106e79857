"""Multi-process training on the CPU: 2 gloo processes launched by torchrun, as a user launches them.

The workers (tests/training/dist_worker.py) report what each rank trained on and wrote; these tests
compare the reports with each other and with 1-process runs.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from vidman.runs import latest_checkpoint
from vidman.training.sampling import shard_of, step_indices
from vidman.training.trainer import TrainConfig, lr_at, train

from tests.helpers.toy import N, RecordingSource, Toy, toy_config

ROOT = Path(__file__).resolve().parents[2]


def torchrun(*args, procs=2, timeout=300):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}",
           str(ROOT / "tests" / "training" / "dist_worker.py"), *map(str, args)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]


def rows(run):
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def test_shards_are_disjoint_slices_that_make_the_global_batch():
    for procs, accum in [(1, 1), (2, 1), (1, 2), (2, 2), (4, 3)]:
        whole = step_indices(50, 24, seed=5, step=7)
        shards = {shard_of(m, r, procs): step_indices(50, 24, 5, 7, m, r, procs, accum)
                  for m in range(accum) for r in range(procs)}
        assert sorted(shards) == list(range(procs * accum))
        assert np.array_equal(np.concatenate([shards[k] for k in sorted(shards)]), whole)  # same samples, any layout
        assert all(len(s) == 24 // (procs * accum) for s in shards.values())
        assert np.array_equal(step_indices(50, 24, 5, 7, 0, procs - 1, procs, accum), shards[procs - 1])  # deterministic
    assert not np.array_equal(step_indices(50, 24, 5, 7), step_indices(50, 24, 5, 8))  # a new draw each step
    with pytest.raises(ValueError, match="multiple of 6"):
        step_indices(50, 8, 0, 0, processes=2, grad_accum=3)
    with pytest.raises(ValueError, match="multiple of grad_accum"):
        TrainConfig(batch_size=10, grad_accum=3)


@pytest.mark.slow
def test_two_gloo_processes_match_one_process_and_resume_bit_identically(tmp_path):
    """2 processes x 4 samples = 1 process x 2 micro-batches x 4: the same shards and noise, so the
    losses agree to float rounding (rtol 1e-5; measured: equal on this fp32 toy), parameters agree on both ranks,
    only rank 0 writes, and a run stopped at step 3 resumes bit-identically."""
    rep = tmp_path / "reports"
    rep.mkdir()
    torchrun("toy", tmp_path / "a", rep, 6)
    torchrun("toy", tmp_path / "b", rep, 3)  # the "interrupted" run: only its checkpoint survives
    torchrun("toy", tmp_path / "b", rep, 6)  # fresh processes resume from step 3
    one = RecordingSource()
    train(Toy(), one, toy_config(6, grad_accum=2), tmp_path / "one")

    a0, a1 = (json.loads((rep / f"a-6-rank{r}.json").read_text()) for r in (0, 1))
    assert a0["digest"] == a1["digest"]  # parameters identical on both ranks
    for step in range(6):  # each rank trained on its own shard of the step's global batch
        assert a0["indices"][step] == list(step_indices(N, 8, 0, step, 0, 0, 2))
        assert a1["indices"][step] == list(step_indices(N, 8, 0, step, 0, 1, 2))
        assert a0["indices"][step] + a1["indices"][step] == one.seen[2 * step] + one.seen[2 * step + 1]
    ra, r1 = rows(tmp_path / "a"), rows(tmp_path / "one")
    assert [r["step"] for r in ra] == list(range(1, 7))  # one row per step: rank 1 logged nothing
    # the schedule steps once per optimizer step (the logged lr is the next step's, as in a 1-process run)
    assert [r["lr"] for r in ra] == pytest.approx([lr_at(s, toy_config(6)) for s in range(1, 7)])
    assert [r["loss"] for r in ra] == pytest.approx([r["loss"] for r in r1], rel=1e-5)
    # only rank 0 writes checkpoints, metrics, TensorBoard
    assert a1["writes"] == [] and any("metrics.jsonl" in w for w in a0["writes"])
    assert any("/tb" in w for w in a0["writes"]) and any("checkpoints" in w for w in a0["writes"])
    assert json.loads((latest_checkpoint(tmp_path / "a") / "state.json").read_text())["processes"] == 2

    # the resumed run's continuation is bit-identical to the uninterrupted run
    b0, b1 = (json.loads((rep / f"b-6-rank{r}.json").read_text()) for r in (0, 1))
    assert b0["digest"] == b1["digest"] == a0["digest"]
    assert b0["indices"] == a0["indices"][3:] and b1["indices"] == a1["indices"][3:]
    ma, mb = (load_file(latest_checkpoint(tmp_path / d) / "model.safetensors") for d in "ab")
    assert all(torch.equal(ma[k], mb[k]) for k in ma)
    ea, eb = (load_file(latest_checkpoint(tmp_path / d) / "ema.safetensors") for d in "ab")
    assert all(torch.equal(ea[k], eb[k]) for k in ea)
    assert [r["loss"] for r in rows(tmp_path / "b")] == [r["loss"] for r in ra]


@pytest.fixture(scope="module")
def stage_runs(tmp_path_factory):
    """A tiny LeRobot dataset, a VAE trained 2 steps on it, and the stages trained on it by 2 DDP
    processes (the reference of the FSDP test): (dataset, vae, runs directory, reports directory)."""
    from vidman.training.configs import VAETrainConfig
    from vidman.training.vae import train_vae_on_dataset

    from tests.helpers.lerobot_fixtures import write_tiny_dataset

    tmp = tmp_path_factory.mktemp("stages")
    root = write_tiny_dataset(tmp / "ds" / "tiny")
    vae = tmp / "vae"
    train_vae_on_dataset(str(root), str(vae), VAETrainConfig.resolve(steps=2, batch_size=4), progress=False)
    rep = tmp / "reports"
    rep.mkdir()
    torchrun("stages", root, vae, tmp / "ddp", rep)
    return root, vae, tmp, rep


def reports(rep, name):
    return [json.loads((rep / f"{name}-rank{r}.json").read_text()) for r in (0, 1)]


@pytest.mark.slow
def test_stage1_and_stage2_train_in_two_gloo_processes(stage_runs):
    """The library's stages under torchrun: identical parameters on both ranks after each stage, and
    every file of the run directories (run.json, checkpoints, metrics, TensorBoard, model export)
    written by rank 0 alone."""
    _, _, tmp, rep = stage_runs
    r0, r1 = reports(rep, "ddp")
    assert set(r0["digest"]) == {"s1", "s2"} and r0["digest"] == r1["digest"]
    assert r1["writes"] == []
    for stage in ("s1", "s2"):
        run = tmp / "ddp" / stage
        assert (run / "model" / "config.json").exists() and (run / "run.json").exists()
        assert [r["step"] for r in rows(run)] == [1, 2]
        assert any(f"{stage}/model" in w for w in r0["writes"]) and any(f"{stage}/run.json" in w for w in r0["writes"])


@pytest.mark.slow
def test_bc_trains_in_two_gloo_processes_by_steps_and_by_seconds(stage_runs):
    """The image BC baseline under torchrun: the same weights on both ranks, every file written by rank 0
    alone, and with a wall-clock budget both ranks take rank 0's step count (budget.json)."""
    root, _, tmp, rep = stage_runs
    for name, budget in (("bc_steps", "steps:3"), ("bc_seconds", "seconds:2")):
        torchrun("bc", root, tmp / name, rep, budget)
        r0, r1 = reports(rep, name)
        assert r0["digest"] == r1["digest"] and r0["steps"] == r1["steps"], (r0["steps"], r1["steps"])
        assert r1["writes"] == [] and any(f"{name}/model" in w for w in r0["writes"])
        run = tmp / name
        assert (run / "model" / "config.json").exists() and (run / "run.json").exists()
        if budget.startswith("seconds"):
            assert r0["steps"][-1] == json.loads((run / "budget.json").read_text())["steps"]
        else:
            assert r0["steps"] == [3] and [r["step"] for r in rows(run)] == [1, 2, 3]


def same_format(a: Path, b: Path) -> None:
    """Checkpoints ``a`` and ``b`` hold the same files, tensor names, shapes and dtypes, and the same
    optimizer/scheduler structure (the RNG states aside: they are values)."""
    assert sorted(f.name for f in a.iterdir()) == sorted(f.name for f in b.iterdir())
    for name in ("model", "ema", "optimizer"):
        ta, tb = load_file(a / f"{name}.safetensors"), load_file(b / f"{name}.safetensors")
        assert {k: (v.shape, v.dtype) for k, v in ta.items()} == {k: (v.shape, v.dtype) for k, v in tb.items()}, name
    ja, jb = ({k: v for k, v in json.loads((c / "optimizer.json").read_text())["__dict__"] if k != "rng"} for c in (a, b))
    assert ja == jb


@pytest.mark.slow
def test_fsdp_stages_match_one_process_and_ddp_resume_bit_identically_and_export(stage_runs):
    """Stage 1 and stage 2 under FSDP (TrainConfig.fsdp: FSDP2, one unit per STDiT block and adapter)
    on 2 gloo processes, 2 steps each.
    - The losses equal a 1-process run of the same global batch in 2 micro-batches (the same shards
      and noise) to rtol 1e-5 (measured: equal; bf16 autocast on this AMX CPU).
    - The gathered parameters are the same on both ranks; they match DDP's to 1e-3 (measured: equal
      after stage 1; after stage 2 at most 7e-5, on the qkv bias, whose key part has an exactly zero
      gradient: AdamW scales the reductions' different rounding up to +-lr).
    - The checkpoints have DDP's (the 1-process) format, and the exported models load in this process
      with the EMA weights of the last checkpoint.
    - A stage 2 stopped after step 1 and relaunched ends bit-identical to the uninterrupted FSDP run.
    - With activation checkpointing per STDiT block (the paper preset's) both stages end bit-identical."""
    from vidman.models.vidman import VidManPolicy
    from vidman.models.world_model import load_world_model

    root, vae, tmp, rep = stage_runs
    torchrun("stages", root, vae, tmp / "fsdp", rep, 1, 1)
    torchrun("stages", root, vae, tmp / "one", rep, 2, 0, procs=1)
    torchrun("stages", root, vae, tmp / "cut", rep, 1, 1, 1)  # stage 2 stops after step 1 ...
    torchrun("stages", root, vae, tmp / "cut", rep, 1, 1, 2)  # ... and fresh processes resume it
    torchrun("stages", root, vae, tmp / "recompute", rep, 1, 1, 2, 1)
    f0, f1 = reports(rep, "fsdp")
    assert f0["digest"] == f1["digest"] and f1["writes"] == []
    for stage in ("s1", "s2"):
        fsdp, ddp, one = (tmp / d / stage for d in ("fsdp", "ddp", "one"))
        assert [r["loss"] for r in rows(fsdp)] == pytest.approx([r["loss"] for r in rows(one)], rel=1e-5)
        assert [r["loss"] for r in rows(fsdp)] == pytest.approx([r["loss"] for r in rows(ddp)], rel=1e-5)
        cf, cd = latest_checkpoint(fsdp), latest_checkpoint(ddp)
        assert json.loads((cf / "state.json").read_text())["fsdp"] is True
        same_format(cf, cd)
        mf, md = load_file(cf / "model.safetensors"), load_file(cd / "model.safetensors")
        assert all(torch.allclose(mf[k], md[k], rtol=0, atol=1e-3) for k in mf)
        # the export is the last checkpoint's EMA, loaded by a plain 1-process reader
        ema = load_file(cf / "ema.safetensors")
        model = VidManPolicy.from_pretrained(fsdp / "model").net if stage == "s2" else load_world_model(fsdp)[0]
        own = model.state_dict()
        assert len(ema) > 10 and all(torch.equal(own[k], v) for k, v in ema.items())
    cut, whole = latest_checkpoint(tmp / "cut" / "s2"), latest_checkpoint(tmp / "fsdp" / "s2")
    assert json.loads((cut / "state.json").read_text())["step"] == 2
    for name in ("model", "ema"):
        a, b = load_file(cut / f"{name}.safetensors"), load_file(whole / f"{name}.safetensors")
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    oa, ob = (load_file(c / "optimizer.safetensors") for c in (cut, whole))
    assert all(torch.equal(oa[k], ob[k]) for k in oa if "/optimizer/" in k)
    assert [r["loss"] for r in rows(tmp / "cut" / "s2")] == [r["loss"] for r in rows(tmp / "fsdp" / "s2")]
    assert reports(rep, "cut")[0]["digest"] == f0["digest"]
    assert reports(rep, "recompute")[0]["digest"] == f0["digest"]
    for stage in ("s1", "s2"):
        assert [r["loss"] for r in rows(tmp / "recompute" / stage)] == [r["loss"] for r in rows(tmp / "fsdp" / stage)]


@pytest.mark.slow
def test_fsdp_toy_matches_ddp_and_resumes_bit_identically(tmp_path):
    """The toy under FSDP on 2 gloo processes: losses equal DDP's to rtol 1e-5 (measured: equal),
    parameters to 1e-6 (measured: 2e-9), checkpoints in DDP's format; a run stopped at step 3 and
    relaunched ends bit-identical to an uninterrupted FSDP run (weights, EMA, AdamW state, losses).
    With 2 micro-batches per step (reduce-scattered one by one) it matches 1 process x 4 micro-batches."""
    rep = tmp_path / "reports"
    rep.mkdir()
    torchrun("toy", tmp_path / "ddp", rep, 6)
    torchrun("toy", tmp_path / "a", rep, 6, 1, 1)
    torchrun("toy", tmp_path / "b", rep, 3, 1, 1)  # the "interrupted" run: only its checkpoint survives
    torchrun("toy", tmp_path / "b", rep, 6, 1, 1)  # fresh processes resume from step 3
    torchrun("toy", tmp_path / "acc", rep, 6, 2, 1)
    train(Toy(), RecordingSource(), toy_config(6, grad_accum=4), tmp_path / "one")
    assert [r["loss"] for r in rows(tmp_path / "acc")] == pytest.approx([r["loss"] for r in rows(tmp_path / "one")], rel=1e-5)
    a0, a1 = (json.loads((rep / f"a-6-rank{r}.json").read_text()) for r in (0, 1))
    assert a0["digest"] == a1["digest"] and a1["writes"] == []  # whole on both ranks; rank 1 wrote nothing
    ra, rd = rows(tmp_path / "a"), rows(tmp_path / "ddp")
    assert [r["loss"] for r in ra] == pytest.approx([r["loss"] for r in rd], rel=1e-5)
    ca, cb, cd = (latest_checkpoint(tmp_path / d) for d in ("a", "b", "ddp"))
    same_format(ca, cd)
    ma, md = load_file(ca / "model.safetensors"), load_file(cd / "model.safetensors")
    assert all(torch.allclose(ma[k], md[k], rtol=0, atol=1e-6) for k in ma)
    for name in ("model", "ema", "optimizer"):
        ta, tb = load_file(ca / f"{name}.safetensors"), load_file(cb / f"{name}.safetensors")
        assert all(torch.equal(ta[k], tb[k]) for k in ta if "/rng/" not in k), name
    assert [r["loss"] for r in rows(tmp_path / "b")] == [r["loss"] for r in ra]


@pytest.mark.slow
def test_ctrl_c_under_torchrun_checkpoints_the_step_and_resumes_bit_identically(tmp_path):
    """Ctrl-C in the terminal (SIGINT to torchrun and both workers; torchrun then SIGTERMs them):
    both ranks stop at the same step boundary, rank 0 checkpoints it, and the relaunched run's
    continuation equals an uninterrupted 2-process run to the same step."""
    import signal
    import time

    rep = tmp_path / "reports"
    rep.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(ROOT / "tests" / "training" / "dist_worker.py"), "toy", str(tmp_path / "b"), str(rep), "1000000"]
    p = subprocess.Popen(cmd, env=env, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpts = tmp_path / "b" / "checkpoints"
    deadline = time.time() + 180
    while not (ckpts.is_dir() and any(ckpts.glob("step-*"))) and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)  # what the terminal does on Ctrl-C: the whole foreground group
    p.communicate(timeout=120)
    last = latest_checkpoint(tmp_path / "b")
    state = json.loads((last / "state.json").read_text())
    stop = state["step"]
    # the step it stopped at is checkpointed (as "interrupted", unless it was a periodic checkpoint anyway)
    assert state.get("interrupted") is True or stop % toy_config(1).ckpt_every == 0
    assert rows(tmp_path / "b")[-1]["step"] == stop and state["processes"] == 2  # no step lost
    torchrun("toy", tmp_path / "b", rep, stop + 3)  # relaunch: resumes from the interrupted step
    torchrun("toy", tmp_path / "a", rep, stop + 3)  # the uninterrupted reference
    ma, mb = (load_file(latest_checkpoint(tmp_path / d) / "model.safetensors") for d in "ab")
    assert all(torch.equal(ma[k], mb[k]) for k in ma)
    ra, rb = rows(tmp_path / "a"), rows(tmp_path / "b")
    assert [r["loss"] for r in rb] == [r["loss"] for r in ra] and len(ra) == stop + 3


def test_a_weighted_source_shards_its_weighted_draw_the_same_way(tmp_path):
    """A source with ``sample_weights`` (a weighted mixture): each step's global batch is one weighted
    draw keyed by (seed, step), cut into the same per-rank, per-micro-batch shards."""
    w = np.r_[np.zeros(N // 2), np.ones(N // 2)]  # only the second half is ever drawn
    whole = step_indices(N, 24, 5, 7, weights=w / w.sum())
    assert (whole >= N // 2).all()
    shards = [step_indices(N, 24, 5, 7, m, r, 2, 3, w / w.sum()) for m in range(3) for r in range(2)]
    assert np.array_equal(np.concatenate(shards), whole)

    class Weighted(RecordingSource):
        sample_weights = torch.from_numpy(w)

    src = Weighted()
    train(Toy(), src, TrainConfig(steps=3, batch_size=8, grad_accum=2, progress=False), tmp_path / "w")
    assert all(i >= N // 2 for b in src.seen for i in b)
    assert sum(src.seen[:2], []) == list(step_indices(N, 8, 0, 0, weights=w / w.sum()))
    bad = Weighted()
    bad.sample_weights = np.ones(3)
    with pytest.raises(ValueError, match="sample_weights"):
        train(Toy(), bad, TrainConfig(steps=1, batch_size=8, progress=False), tmp_path / "bad")
