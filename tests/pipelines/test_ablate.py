"""Unit tests of ``vidman ablate`` (variant table, resume); the result tables are tests/evaluation/test_tables.py,
BC training is tests/training/test_bc.py.

No real training of VidMan here: the heavy steps are replaced by fakes that write what the real
ones write (train_result.json) and count their calls.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

import vidman.pipelines.ablate as ab
import vidman.pipelines.ablation_axes as axes
import vidman.training.bc as bcmod

PROF = ab.ablate_profile("ablate")


# -- the variant table ---------------------------------------------------------------------------

def _configs(name, seed=0):
    v = ab.VARIANTS[name]
    return ab.stage1_config(v, PROF, seed), ab.stage2_config(v, PROF, seed)


def test_reference_variant_is_the_paper_default():
    s1, s2 = _configs("vidman", seed=3)
    w = s1.window
    assert (w.history, w.future, w.interval, w.cameras) == (2, 2, 3, PROF.cameras)
    assert s1.steps == PROF.stage1_steps and s1.seed == 3 and s2.seed == 3
    assert ab.stage1_dir(Path("/o"), ab.VARIANTS["vidman"], 3) == Path("/o/stage1/m2n2s3/seed3")
    assert s2.steps == PROF.stage2_steps
    assert (s2.variant, s2.future_input, s2.freeze_backbone) == ("adapter", "noise", False)
    assert s2.wrist_cameras == PROF.wrist_cameras


@pytest.mark.parametrize("name, key, value", [
    ("cotrain", "variant", "cotrain"), ("no_adapter", "variant", "no_adapter"), ("frozen", "freeze_backbone", True),
    ("zeros", "future_input", "zeros"), ("clean", "future_input", "clean"),
])
def test_stage2_variants_change_one_stage2_setting_and_share_stage1(name, key, value):
    s1, s2 = _configs(name)
    ref_s1, ref_s2 = _configs("vidman")
    assert getattr(s2, key) == value
    assert dataclasses.replace(s2, **{key: getattr(ref_s2, key)}) == ref_s2  # everything else is the reference's
    assert s1 == ref_s1  # so is stage 1, whose run they share
    assert ab.stage1_dir(Path("/o"), ab.VARIANTS[name], 0) == ab.stage1_dir(Path("/o"), ab.VARIANTS["vidman"], 0)


@pytest.mark.parametrize("name, window", [("interval1", (2, 2, 1)), ("interval2", (2, 2, 2)), ("interval4", (2, 2, 4)),
                                          ("mn11", (1, 1, 3)), ("mn21", (2, 1, 3))])
def test_window_variants_get_their_own_stage1(name, window):
    s1, s2 = _configs(name)
    w = s1.window
    assert (w.history, w.future, w.interval) == window
    m, n, s = window
    assert ab.stage1_dir(Path("/o"), ab.VARIANTS[name], 0) == Path(f"/o/stage1/m{m}n{n}s{s}/seed0")
    assert (s2.history, s2.future, s2.interval, s2.cameras) == (None,) * 4  # stage 2 inherits its stage-1 run's window


def test_the_gpt_variant_changes_only_stage1s_backbone_and_gets_its_own_stage1():
    s1, s2 = _configs("gpt")
    ref_s1, ref_s2 = _configs("vidman")
    assert s1.backbone == "gpt" and ref_s1.backbone == "stdit"
    assert dataclasses.replace(s1, backbone="stdit") == ref_s1 and s2 == ref_s2  # same data, budgets and stage 2
    assert ab.stage1_dir(Path("/o"), ab.VARIANTS["gpt"], 0) == Path("/o/stage1/m2n2s3-gpt/seed0")
    assert ab.resolve_variants("gpt") == ["gpt"]


def test_stage2_only_and_bc():
    s1, s2 = _configs("stage2_only")
    assert s1 is None
    assert s2.steps == PROF.stage1_steps + PROF.stage2_steps  # same optimizer steps
    assert (s2.history, s2.future, s2.interval, s2.cameras) == (2, 2, 3, PROF.cameras)
    assert _configs("bc") == (None, None)
    assert not ab.VARIANTS["clean"].closed_loop and all(v.closed_loop for n, v in ab.VARIANTS.items() if n != "clean")


def test_a_profile_with_shifted_views_gives_them_to_both_stages_and_bc():
    prof = dataclasses.replace(PROF, shift_views=8, shift_pad=4)
    two = ab.VARIANTS["vidman"]
    s1, s2 = ab.stage1_config(two, prof, 0), ab.stage2_config(two, prof, 0)
    scratch, bc = ab.stage2_config(ab.VARIANTS["stage2_only"], prof, 0), ab.bc_config(ab.VARIANTS["bc"], prof, 0, steps=5)
    for cfg in (s1, s2, scratch, bc):
        assert (cfg.shift_views, cfg.shift_pad) == (8, 4) and len(cfg.shifts) == 9  # view 0 and 8 shifted
    assert s1.shifts == s2.shifts  # stage 2 finds stage 1's views of the video camera in the cache
    assert (_configs("vidman")[0].shift_views, _configs("vidman")[1].shift_views) == (0, 0)  # off by default


def test_every_axis_row_names_a_variant_and_carries_its_paper_number():
    """Each row of the table is a variant that ``ablate`` can train, and its paper number is the one
    evaluation/paper.py holds for that setting (the one copy, checked against docs/METHOD.md in
    tests/evaluation/test_paper.py)."""
    from vidman.evaluation.paper import BRIDGE_FUTURE_INPUT, CALVIN_ABLATIONS

    rows = {(axis, name): num for axis, _, entries in axes.AXES for name, _, num in entries}
    assert {name for _, name in rows} == set(ab.VARIANTS)  # every variant has a row, every row a variant
    calvin = CALVIN_ABLATIONS
    expected = {("Training stages", "stage2_only"): calvin["pretraining"]["none"],
                ("Stage-2 objective", "cotrain"): calvin["stage-2 loss"]["co-train (video + action)"],
                ("Adapter", "no_adapter"): calvin["adapter"]["none (tokens before blocks)"],
                ("Adapter", "frozen"): calvin["adapter"]["frozen VDT"],
                ("Frame interval s", "interval1"): calvin["frame interval"]["1"],
                ("Frame interval s", "interval2"): calvin["frame interval"]["2"],
                ("Frame interval s", "interval4"): calvin["frame interval"]["4"],
                ("History / future frames (m, n)", "mn11"): calvin["(m, n)"]["(1,1)"],
                ("History / future frames (m, n)", "mn21"): calvin["(m, n)"]["(2,1)"]}
    for key, value in expected.items():
        assert float(rows[key]) == value, key
    for axis, metric, _ in axes.AXES:
        if metric == axes.CALVIN:  # the reference configuration is VidMan's CALVIN avg len
            assert float(rows[(axis, "vidman")]) == 3.42, axis
    for name, setting in (("vidman", "pure noise"), ("zeros", "zeros"), ("clean", "clean future latents")):
        assert [float(x) for x in rows[("Stage-2 future input", name)].split(" / ")] == list(BRIDGE_FUTURE_INPUT[setting])


def test_resolve_variants():
    assert ab.resolve_variants(None) == list(ab.VARIANTS)
    assert ab.resolve_variants(["interval4", "two-stage", "noise"]) == ["vidman", "interval4"]  # table order, aliases
    assert ab.resolve_variants("bc") == ["vidman", "bc"]  # bc's budget is vidman's wall-clock
    with pytest.raises(ValueError, match=r"unknown ablation variant 'intervl1'.*valid names: .*interval1"):
        ab.resolve_variants(["vidman", "intervl1"])
    with pytest.raises(ValueError, match="no ablation variant"):
        ab.resolve_variants([])
    with pytest.raises(ValueError, match="unknown budget 'nope'"):
        ab.ablate_profile("nope")


# -- resume / skip -------------------------------------------------------------------------------

class _Fakes:
    """Stand-ins for the heavy steps: record calls, write train_result.json like the real ones."""

    def __init__(self, monkeypatch):
        self.calls: list[tuple] = []
        m = monkeypatch
        import vidman.sim.collect as collect_mod
        import vidman.training.vae as vae_mod

        # the shared data phase (quickstart.prepare_data) imports these at call time
        m.setattr(collect_mod, "collect_metaworld", lambda cfg, *a, **k: self.calls.append(("collect", tuple(cfg.tasks))) or {})
        m.setattr(vae_mod, "train_vae_on_dataset", lambda *a, **k: self.calls.append(("vae",)) or {})
        m.setattr(ab, "pretrain", self.pretrain)
        m.setattr(ab, "finetune", self.finetune)
        m.setattr(bcmod, "train_bc", self.train_bc)
        m.setattr(ab, "eval_offline", lambda run, seed: self._offline(run))
        m.setattr(ab, "eval_metaworld", lambda run, cfg: self._closed(run))

    @staticmethod
    def _done(out, seconds):
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "train_result.json").write_text(json.dumps({"seconds": seconds}))
        (Path(out) / "run.json").write_text(json.dumps({"code_version": "abc1234"}))
        return Path(out)

    def pretrain(self, data, out, cfg, vae):
        w = cfg.window
        self.calls.append(("pretrain", (w.history, w.future, w.interval), cfg.seed))
        return self._done(out, 100.0)

    def finetune(self, data, out, cfg, init=None, vae=None):
        self.calls.append(("finetune", Path(out).parent.name, cfg.seed, init))
        return self._done(out, 50.0)

    def train_bc(self, data, out, cfg):
        self.calls.append(("bc", cfg.seconds, cfg.seed))
        return self._done(out, cfg.seconds)

    def _offline(self, run):
        self.calls.append(("offline", Path(run).parent.name))
        return {"mse": 1.0, "xyz_accuracy": 0.5, "angle_accuracy": 0.5, "gripper_accuracy": 1.0,
                "baseline_mean_action": {"mse": 2.0}}

    def _closed(self, run):
        self.calls.append(("closed", Path(run).parent.name))
        return {"mean_success": 0.5, "tasks": {"drawer-close-v3": {"success_rate": 0.5}}}

    def of(self, kind):
        return [c for c in self.calls if c[0] == kind]


def test_runs_each_phase_once_and_resumes(tmp_path, monkeypatch):
    f = _Fakes(monkeypatch)
    res = ab.ablate(str(tmp_path), "ablate-smoke", ["vidman", "clean", "interval1", "bc"], seeds=2, workers=1)
    assert [c[1] for c in f.of("collect")] == [("drawer-close-v3",), ("drawer-open-v3",)] and len(f.of("vae")) == 1
    assert sorted(f.of("pretrain")) == [("pretrain", (2, 2, 1), 0), ("pretrain", (2, 2, 1), 1),
                                        ("pretrain", (2, 2, 3), 0), ("pretrain", (2, 2, 3), 1)]  # clean shares vidman's
    assert len(f.of("finetune")) == 6
    assert ("finetune", "clean", 1, str(tmp_path / "stage1" / "m2n2s3" / "seed1")) in f.calls
    assert f.of("bc") == [("bc", 150.0, 0), ("bc", 150.0, 1)]  # vidman's stage 1 + stage 2 seconds
    assert sorted(c[1] for c in f.of("closed")) == ["bc", "bc", "interval1", "interval1", "vidman", "vidman"]  # clean: none
    assert len(f.of("offline")) == 8
    for name in ("vidman", "clean", "interval1", "bc"):
        assert (tmp_path / "runs" / name / "seed1" / "train_result.json").exists()
    assert res["variants"]["vidman"]["seconds"] == (150.0, 0.0, 2)
    assert res["variants"]["clean"]["success"] is None
    assert (tmp_path / "results.md").exists() and (tmp_path / "results.html").exists()
    assert res["commits"] == ["abc1234"] and res["runs"]["bc"][1]["commit"] == "abc1234"  # each run's code, named
    assert "(vidman abc1234)" in (tmp_path / "results.md").read_text()

    n = len(f.calls)
    again = ab.ablate(str(tmp_path), "ablate-smoke", ["vidman", "clean", "interval1", "bc"], seeds=2, workers=1)
    assert len(f.calls) == n  # everything was done: nothing reruns
    assert again["variants"] == res["variants"]

    ab.ablate(str(tmp_path), "ablate-smoke", ["cotrain"], seeds=1, workers=1)  # a new variant reuses stage 1 and data
    new = f.calls[n:]
    assert [c[0] for c in new] == ["finetune", "offline", "closed"] and new[0][1] == "cotrain"


def test_bc_needs_its_vidman_budget(tmp_path, monkeypatch):
    _Fakes(monkeypatch)
    phases = ab.Phases(tmp_path)
    from rich.console import Console

    with pytest.raises(RuntimeError, match="vidman run of this seed must be trained first"):
        ab.run_variant(ab.VARIANTS["bc"], ab.ablate_profile("ablate-smoke"), 0, tmp_path, phases, Console(quiet=True),
                       [], "d", ["drawer-close-v3"], 1)
    with pytest.raises(ValueError, match="--seeds must be >= 1"):
        ab.ablate(str(tmp_path), "ablate-smoke", None, seeds=0)
    with pytest.raises(ValueError, match="shift_views / shift_pad: 30 shifted views need more than the 24 distinct"):
        ab.ablate(str(tmp_path / "shifts"), "ablate-smoke", ["vidman"], shift_views=30, shift_pad=2)
    assert not (tmp_path / "shifts" / "profile.json").exists()  # refused before anything is recorded


def test_ablate_cpu_reproduces_the_recorded_runs_profile_and_stage1_parametrisation():
    """The ablate-cpu profile is the one the recorded run (docs/results/ablate-cpu/results.json) ran,
    its stage-1 parametrisation included, so re-running its command reproduces it whatever the preset
    defaults become."""
    from dataclasses import asdict
    from pathlib import Path

    recorded = json.loads((Path(__file__).resolve().parents[2] / "docs/results/ablate-cpu/results.json").read_text())
    prof = ab.ablate_profile("ablate-cpu")
    now = json.loads(json.dumps(asdict(prof)))  # tuples read back as lists
    assert {k: v for k, v in now.items() if k in recorded["profile"]} == recorded["profile"]
    assert {k: now[k] for k in set(now) - set(recorded["profile"])} == {"shift_views": 0, "shift_pad": 4, "val_every": 5}  # added since: off
    cfg = ab.stage1_config(ab.VARIANTS["vidman"], prof, 0)
    assert cfg.prediction_type == recorded["profile"]["stage1_prediction_type"]
    assert cfg.residual is recorded["profile"]["stage1_residual"]
    assert ab.stage1_config(ab.VARIANTS["vidman"], ab.ablate_profile("ablate"), 0).prediction_type == "v_prediction"  # tiny's


def test_results_record_no_machine_path(tmp_path):
    from vidman.pipelines.ablate import _portable_argv

    out = tmp_path / "study"
    argv = ["/some/venv/bin/vidman", "ablate", "--out", str(out), "--budget", "ablate-smoke"]
    assert _portable_argv(argv, out) == ["vidman", "ablate", "--out", ".", "--budget", "ablate-smoke"]
