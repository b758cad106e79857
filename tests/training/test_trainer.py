import json

import pytest
import torch

from vidman.runs import latest_checkpoint
from vidman.training.trainer import TrainConfig, lr_at, train

from tests.helpers.toy import RecordingSource as ToySource, Toy


def _cfg(steps, **kw):
    return TrainConfig(steps=steps, batch_size=8, lr=1e-2, ckpt_every=5, log_every=1, progress=False, **kw)


def test_lr_schedules():
    c = TrainConfig(lr=1.0, warmup_steps=4, schedule="inverse_sqrt", steps=100)
    assert lr_at(0, c) == pytest.approx(0.25) and lr_at(3, c) == pytest.approx(1.0)
    assert lr_at(15, c) == pytest.approx(0.5)
    assert lr_at(50, TrainConfig(lr=1.0, steps=100)) == 1.0
    with pytest.raises(ValueError, match="schedule"):
        TrainConfig(schedule="linearr")


def test_resume_is_bit_identical(tmp_path):
    ref = Toy()
    train(ref, ToySource(), _cfg(20), tmp_path / "a")
    part = Toy()
    train(part, ToySource(), _cfg(10), tmp_path / "b")  # "killed" after step 10
    resumed = Toy()  # a fresh process: weights come from the checkpoint
    train(resumed, ToySource(), _cfg(20), tmp_path / "b")
    for (k, a), (_, b) in zip(ref.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), k
    rows_a = [json.loads(l) for l in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    rows_b = [json.loads(l) for l in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows_b] == list(range(1, 21))
    assert [r["loss"] for r in rows_a] == [r["loss"] for r in rows_b]
    assert rows_a[-1]["loss"] < rows_a[0]["loss"]
    ckpt = latest_checkpoint(tmp_path / "b")
    assert ckpt.name == "step-0000020" and (ckpt / "ema.safetensors").exists()
    assert len(list((tmp_path / "b" / "checkpoints").iterdir())) == 2  # keep_checkpoints


def test_a_resumed_run_reports_the_training_seconds_of_all_its_segments(tmp_path):
    first = train(Toy(), ToySource(), _cfg(10), tmp_path)  # "killed" after step 10
    second = train(Toy(), ToySource(), _cfg(20), tmp_path)  # another process resumes it
    assert second["seconds"] > first["seconds"] > 0  # all segments, not the last one's
    times = [json.loads(l)["time"] for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert times == sorted(times) and times[10] > times[9] >= first["seconds"] * 0.5  # one clock over both segments


def test_half_written_checkpoint_is_ignored(tmp_path):
    train(Toy(), ToySource(), _cfg(5), tmp_path)
    (tmp_path / "checkpoints" / "step-0000010.tmp").mkdir()  # a crash mid-save
    assert latest_checkpoint(tmp_path).name == "step-0000005"


def _same_weights(a, b):
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_checkpoints_hold_no_pickle_and_restore_the_rng_states(tmp_path):
    import random

    import numpy as np

    train(Toy(), ToySource(), _cfg(5), tmp_path)
    ckpt = latest_checkpoint(tmp_path)
    assert sorted(p.name for p in ckpt.iterdir()) == ["ema.safetensors", "model.safetensors", "optimizer.json",
                                                      "optimizer.safetensors", "state.json"]
    saved = torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()
    torch.manual_seed(123), np.random.seed(5), random.seed(7)
    train(Toy(), ToySource(), _cfg(5), tmp_path)  # nothing left to train: only the resume
    assert torch.equal(torch.get_rng_state(), saved[0])
    assert (np.random.get_state()[1] == saved[1]).all() and random.getstate() == saved[2]


class _Evil:
    """A pickle that runs code when loaded (what a crafted optimizer.pt in a shared run would hold)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('pwned')",)


def test_a_malicious_pickle_in_a_checkpoint_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    train(Toy(), ToySource(), _cfg(10), run)
    newest, older = latest_checkpoint(run), run / "checkpoints" / "step-0000005"
    torch.save({"optimizer": _Evil(marker)}, newest / "optimizer.pt")  # dropped beside a good checkpoint: ignored
    train(Toy(), ToySource(), _cfg(12), run)
    assert not marker.exists()
    for ckpt in (run / "checkpoints").iterdir():  # old-style checkpoints whose optimizer state is a pickle
        (ckpt / "optimizer.safetensors").unlink()
        torch.save({"optimizer": _Evil(marker)}, ckpt / "optimizer.pt")
    with pytest.raises(ValueError, match="optimizer.pt pickle from an older vidman, which is never loaded"):
        train(Toy(), ToySource(), _cfg(14), run)
    assert not marker.exists()


def test_a_corrupt_latest_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys):
    ref = Toy()
    train(ref, ToySource(), _cfg(15), tmp_path / "ref")
    run = tmp_path / "run"
    train(Toy(), ToySource(), _cfg(10), run)
    weights = run / "checkpoints" / "step-0000010" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])  # truncated
    resumed = Toy()
    train(resumed, ToySource(), _cfg(15), run)
    err = capsys.readouterr().err
    assert f"{weights}: not a readable safetensors file" in err
    assert "resuming from" in err and "step-0000005, the newest checkpoint that loads" in err
    assert _same_weights(ref, resumed)
    for c in (run / "checkpoints").iterdir():
        (c / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="no checkpoint under .* loads: .*model.safetensors: not a readable"):
        train(Toy(), ToySource(), _cfg(20), run)


def _interrupt_main_thread():
    import signal
    import threading

    signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)


def _train_interrupted(run, steps, arm):
    """train() with a SIGINT armed by ``arm()`` (returns a canceller); True if the run was interrupted."""
    cancel = arm()
    try:
        try:
            train(Toy(), ToySource(), _cfg(steps), run)
        finally:
            cancel()
    except KeyboardInterrupt:
        return True
    return False


def test_sigint_inside_optimizer_step_checkpoints_a_whole_step(tmp_path):
    """The step in progress completes before the interrupt: the checkpoint is never half a step."""
    from torch.optim.optimizer import register_optimizer_step_post_hook

    ref = Toy()
    train(ref, ToySource(), _cfg(12), tmp_path / "ref")
    calls = []

    def arm():
        def hook(opt, args, kwargs):
            calls.append(1)
            if len(calls) == 7:
                _interrupt_main_thread()  # right after the 7th optimizer.step(), before its scheduler/EMA update
        return register_optimizer_step_post_hook(hook).remove

    assert _train_interrupted(tmp_path / "run", 12, arm)
    ckpt = latest_checkpoint(tmp_path / "run")
    assert ckpt.name == "step-0000007" and json.loads((ckpt / "state.json").read_text())["interrupted"]
    resumed = Toy()
    train(resumed, ToySource(), _cfg(12), tmp_path / "run")
    assert _same_weights(ref, resumed)


def test_sigint_at_random_moments_resumes_bit_identically(tmp_path):
    import random
    import threading
    import time

    ref = Toy()
    t = time.perf_counter()
    train(ref, ToySource(), _cfg(12), tmp_path / "ref")
    seconds = time.perf_counter() - t
    rng, interrupted = random.Random(0), 0
    for trial in range(8):
        def arm():
            timer = threading.Timer(rng.uniform(0.0, seconds), _interrupt_main_thread)
            timer.start()
            return lambda: (timer.cancel(), timer.join())

        run = tmp_path / f"t{trial}"
        interrupted += _train_interrupted(run, 12, arm)
        resumed = Toy()
        train(resumed, ToySource(), _cfg(12), run)
        assert _same_weights(ref, resumed), f"trial {trial}"
    assert interrupted >= 4  # most trials were really interrupted mid-run


def test_resuming_with_other_settings_is_refused_naming_each_field(tmp_path):
    from vidman.runs import refuse_other_settings
    from vidman.training.trainer import schedule_conflicts, train_conflicts

    train(Toy(), ToySource(), _cfg(10), tmp_path)
    with pytest.raises(ValueError, match=r"train.lr=0.01 there, 0.02 now; train.seed=0 there, 1 now"):
        train(Toy(), ToySource(), TrainConfig(**{**_cfg(12).__dict__, "seed": 1, "lr": 2e-2}), tmp_path)
    with pytest.raises(ValueError, match="already taken 10 steps"):  # would export step 10's model as step 5's
        train(Toy(), ToySource(), _cfg(5), tmp_path)
    train(Toy(), ToySource(), TrainConfig(**{**_cfg(12).__dict__, "log_every": 3, "ckpt_every": 4}), tmp_path)  # a longer run, same past: allowed
    # a warm-up derived from --steps changes the past; an unchanged warm-up, or none taken yet, does not
    before = _cfg(100, warmup_steps=10).__dict__
    assert "changes the learning rate of 19 of the 40 steps" in schedule_conflicts(before, _cfg(200, warmup_steps=20), 40)[0]
    assert schedule_conflicts(before, _cfg(200, warmup_steps=10), 40) == []
    assert schedule_conflicts(before, _cfg(200, warmup_steps=20), 0) == []
    cos = _cfg(100, schedule="cosine").__dict__
    assert schedule_conflicts(cos, _cfg(200, schedule="cosine"), 40)  # cosine spreads over all steps
    # run.json: every differing field is named, with dotted keys
    rec = {"stage": "stage1", "config": {"preset": "tiny", "train": json.loads(json.dumps(_cfg(12).__dict__))},
           "data": ["/d/a"], "created": "today"}
    (tmp_path / "run.json").write_text(json.dumps(rec))
    refuse_other_settings(tmp_path, {**rec, "created": "tomorrow"}, train_conflicts=train_conflicts)
    other = {**rec, "config": {**rec["config"], "preset": "small"}, "data": ["/d/b"]}
    with pytest.raises(ValueError, match=r"config.preset='tiny' there, 'small' now; data=\['/d/a'\] there, \['/d/b'\] now"):
        refuse_other_settings(tmp_path, other, train_conflicts=train_conflicts)
