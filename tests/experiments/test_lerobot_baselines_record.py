"""experiments/lerobot_baselines/record.py: the loss curve over resumed lerobot-train segments, and the
table over seeds of the scored checkpoints."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _record():
    spec = importlib.util.spec_from_file_location("lrb_record", ROOT / "experiments" / "lerobot_baselines" / "record.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _line(count: int, total: int, step: str, loss: float, l1: float) -> str:
    # lerobot-train's progress bar and its log line share a terminal line, as in train.log
    return (f"Training:  12%|#         | {count}/{total} [04:36<25:05,  4.30s/step]INFO 2026-12-21 14:30:24 ot_train.py:887 "
            f"step:{step} smpl:400 ep:5 epch:0.14 loss:{loss} grdn:267.759 lr:1.0e-05 l1_loss:{l1} kld_loss:1.190")


def test_losses_of_puts_a_resumed_segment_after_the_first(tmp_path):
    log = tmp_path / "train.log"
    log.write_text("\n".join([
        "INFO ot_train.py:784 cfg.steps=400 (400)", _line(50, 400, "50", 12.5, 0.69), _line(400, 400, "400", 2.7, 0.41),
        "INFO ot_train.py:784 cfg.steps=2000 (2K)",  # --resume from step 400: the bar counts 1600 from 0
        _line(50, 1600, "450", 2.5, 0.39), _line(1600, 1600, "2K", 1.2, 0.21)]))
    assert _record().losses_of(log) == [[50, 12.5, 0.69], [400, 2.7, 0.41], [450, 2.5, 0.39], [2000, 1.2, 0.21]]


def _rec(seed: int, success: dict[int, dict[str, float]]) -> dict:
    return {"train": {"seed": seed, "loss": [[400, 2.0 + seed, None], [1200, 1.0 + seed, None]]},
            "eval": {str(k): {"mean_success": sum(t.values()) / len(t),
                              "tasks": {name: {"success_rate": v} for name, v in t.items()}} for k, t in success.items()}}


def test_table_is_mean_and_std_over_the_seeds_that_scored_each_checkpoint():
    recs = [_rec(0, {400: {"a-v3": 0.0, "b-v3": 0.2}, 1200: {"a-v3": 0.4, "b-v3": 1.0}}),
            _rec(1, {1200: {"a-v3": 0.6, "b-v3": 0.8}})]
    lines = _record().table(recs).splitlines()
    assert lines[0] == "| steps (batch 8) | seeds | loss | a | b | mean |"
    assert lines[2] == "| 400 | 0 | 2.00 | 0.00 | 0.20 | **0.10** |"  # one seed: no spread shown
    assert lines[3] == "| 1200 | 0, 1 | 1.50 ± 0.50 | 0.50 ± 0.10 | 0.90 ± 0.10 | **0.70 ± 0.00** |"


def test_training_segments_count_each_segment_up_to_its_last_checkpoint(tmp_path):
    log = tmp_path / "train.log"
    log.write_text("\n".join([
        "Training:   0%|  | 0/400 [00:00<?, ?step/s]INFO 2026-12-21 15:07:20 ot_train.py:841 Start offline training on a fixed dataset",
        "INFO 2026-12-21 15:31:59 ot_train.py:929 Checkpoint policy after step 400",
        "INFO 2026-12-21 21:15:50 ot_train.py:841 Start offline training on a fixed dataset",  # stopped by a session's end
        "INFO 2026-12-21 21:34:21 ot_train.py:929 Checkpoint policy after step 800",  # ... after this checkpoint
        "INFO 2026-12-21 21:55:36 ot_train.py:841 Start offline training on a fixed dataset",  # killed before any checkpoint
        "Training:  1%|  | 9/1200 [00:30<1:00:00]\rINFO 2026-12-21 21:57:54 ot_train.py:841 Start offline training on a fixed dataset",
        "INFO 2026-12-21 22:52:41 ot_train.py:929 Checkpoint policy after step 2000"]))
    segs = _record().training_segments(log)
    assert [(s["step"], s["seconds"]) for s in segs] == [(400, 1479.0), (800, 1111.0), (None, 0.0), (2000, 3287.0)]


def test_each_segment_names_the_allocator_run_sh_logged_before_it(tmp_path):
    log = tmp_path / "train.log"
    log.write_text("\n".join([
        "INFO 2026-12-21 15:07:20 ot_train.py:841 Start offline training on a fixed dataset",  # a log from before the line
        "INFO 2026-12-21 15:31:59 ot_train.py:929 Checkpoint policy after step 400",
        "run.sh allocator: LD_PRELOAD=/usr/lib/libjemalloc.so.2 MALLOC_CONF=dirty_decay_ms:-1",
        "INFO 2026-12-21 21:15:50 ot_train.py:841 Start offline training on a fixed dataset",
        "INFO 2026-12-21 21:34:21 ot_train.py:929 Checkpoint policy after step 800",
        "run.sh allocator: LD_PRELOAD= MALLOC_CONF=",
        "INFO 2026-12-21 21:55:36 ot_train.py:841 Start offline training on a fixed dataset"]))
    assert [s["allocator"] for s in _record().training_segments(log)] == [
        None, "LD_PRELOAD=/usr/lib/libjemalloc.so.2 MALLOC_CONF=dirty_decay_ms:-1", "LD_PRELOAD= MALLOC_CONF="]


def test_prune_states_keeps_the_models_and_the_last_checkpoints_optimizer_state(tmp_path):
    ckpts = tmp_path / "train" / "checkpoints"
    for step in ("000500", "001000", "001500"):
        for part in ("pretrained_model", "training_state"):
            (ckpts / step / part).mkdir(parents=True)
            (ckpts / step / part / "x.safetensors").write_bytes(b"0")
    assert _record().prune_states(tmp_path) == []  # no `last`: nothing is known to be safe to delete
    (ckpts / "last").symlink_to("001000")  # a run stopped at 1000 whose 1500 save did not finish
    gone = _record().prune_states(tmp_path)
    assert gone == [ckpts / "000500" / "training_state", ckpts / "001500" / "training_state"]
    assert sorted(p.relative_to(ckpts).as_posix() for p in ckpts.glob("*/*")) == [
        "000500/pretrained_model", "001000/pretrained_model", "001000/training_state", "001500/pretrained_model",
        "last/pretrained_model", "last/training_state"]
    (ckpts / "last").unlink()
    (ckpts / "last").symlink_to("002000")  # dangling
    assert _record().prune_states(tmp_path) == []
