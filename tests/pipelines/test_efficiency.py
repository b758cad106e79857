"""``vidman data-efficiency`` (issue #29): which runs each cell trains on which data, the budget rules,
resume, and the table and plot. The heavy steps are fakes that write what the real ones write; the
slow test runs the real pipeline at a tiny budget."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from rich.console import Console

import vidman.pipelines.efficiency as eff
import vidman.training.bc as bcmod
import vidman.training.stages as stages
from vidman.errors import InvalidInput
from vidman.pipelines.profiles import EfficiencyConfig

TASK = "drawer-close-v3"


def _cfg(**kw) -> EfficiencyConfig:
    return EfficiencyConfig([TASK], **{"demos": (2, 4), "videos": (0, 3), "seeds": 1, "others": ["drawer-open-v3"], **kw})


class _Fakes:
    def __init__(self, monkeypatch):
        import vidman.sim.collect as collect_mod
        import vidman.training.vae as vae_mod

        self.calls: list[tuple] = []
        m = monkeypatch
        m.setattr(collect_mod, "collect_metaworld", self.collect)
        m.setattr(vae_mod, "train_vae_on_dataset",
                  lambda data, out, cfg: self.calls.append(("vae", Path(data).name, Path(out).name)) or {})
        m.setattr(stages, "pretrain", self.pretrain)
        m.setattr(stages, "finetune", self.finetune)
        m.setattr(bcmod, "train_bc", self.train_bc)
        m.setattr(eff, "eval_metaworld", self.closed)

    @staticmethod
    def _done(out, seconds):
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "train_result.json").write_text(json.dumps({"seconds": seconds}))
        return Path(out)

    def collect(self, cfg, out, **kw):
        self.calls.append(("collect", Path(out).name, cfg.episodes_per_task, cfg.seed, cfg.video_only))
        return {}

    def pretrain(self, data, out, cfg, vae):
        self.calls.append(("pretrain", Path(out).parent.name, [Path(d).name for d in data], cfg.backbone, cfg.val_every,
                           Path(vae).name))
        return self._done(out, 100.0)

    def finetune(self, data, out, cfg, init=None, vae=None, cotrain=None):
        run = Path(out)
        self.calls.append(("finetune", f"{run.parent.parent.name}/{run.parent.name}", cfg.steps, cfg.variant,
                           Path(init).parent.name if init else None, [Path(c).name for c in cotrain or []],
                           Path(vae).name if vae else None))
        return self._done(out, 50.0)

    def train_bc(self, data, out, cfg):
        self.calls.append(("bc", Path(out).parent.parent.name, cfg.seconds, cfg.shift_views))
        return self._done(out, cfg.seconds)

    def closed(self, run, cfg):
        self.calls.append(("closed", str(Path(run).relative_to(Path(run).parents[2]))))
        rate = {"vidman": 0.6, "cotrain": 0.7, "gpt": 0.5, "stage2_only": 0.4, "bc": 0.8}[Path(run).parent.name]
        return {"mean_success": rate, "tasks": {TASK: {"success_rate": rate}}}

    def of(self, kind):
        return [c[1:] for c in self.calls if c[0] == kind]


def test_each_arm_trains_on_its_data_once_and_the_study_resumes(tmp_path, monkeypatch):
    f = _Fakes(monkeypatch)
    cfg = _cfg(stage1_steps=10, stage2_steps=20)
    res = eff.data_efficiency(tmp_path, cfg, Console(quiet=True))
    # demos of seed 0 (the held-out configurations are theirs), videos of another seed, video only
    assert sorted(f.of("collect")) == [("demos2", 2, 0, False), ("demos4", 4, 0, False), ("others", 5, 1, False),
                                       ("videos3", 3, 2, True)]
    assert f.of("vae") == [("demos2", "n2"), ("demos4", "n4")]  # a VAE per N, on that N's demos alone
    assert f.of("pretrain") == [  # stage 1 on every video of its cell, on its N's VAE; VidMan-GPT in the M > 0 cells alone
        ("n2m0", ["demos2", "others"], "stdit", 0, "n2"), ("n2m3", ["demos2", "videos3", "others"], "stdit", 0, "n2"),
        ("n2m3-gpt", ["demos2", "videos3", "others"], "gpt", 0, "n2"),
        ("n4m0", ["demos4", "others"], "stdit", 0, "n4"), ("n4m3", ["demos4", "videos3", "others"], "stdit", 0, "n4"),
        ("n4m3-gpt", ["demos4", "videos3", "others"], "gpt", 0, "n4")]
    tune = {c[0]: c[1:] for c in f.of("finetune") if c[0].startswith("n2")}  # stage 2 reads its stage 1's VAE
    assert tune == {"n2m0/vidman": (20, "adapter", "n2m0", [], None), "n2m0/stage2_only": (30, "adapter", None, [], "n2"),
                    "n2m3/vidman": (20, "adapter", "n2m3", [], None),
                    "n2m3/cotrain": (20, "cotrain", "n2m3", ["videos3"], None), "n2m3/gpt": (20, "adapter", "n2m3-gpt", [], None)}
    assert f.of("bc") == [("n2m0", 150.0, 8), ("n4m0", 150.0, 8)]  # the vidman arm's stage 1 + 2 seconds, same views
    assert len(f.of("closed")) == 12
    rows = {(r["arm"], r["n"], r["m"]): r for r in res["rows"]}
    assert rows[("bc", 2, 3)]["mean"] == rows[("bc", 2, 0)]["mean"] == (0.8, 0.0, 1)  # a video-free arm in every M row
    assert rows[("cotrain", 4, 3)]["stage1_minutes"][0] == pytest.approx(100 / 60)
    assert ("cotrain", 2, 0) not in rows and ("gpt", 2, 0) not in rows
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["runs"]["n2m3/cotrain"]["0"]["run"] == "runs/n2m3/cotrain/seed0"  # no machine path
    assert len(saved["commits"]) == 1 and saved["runs"]["n2m3/cotrain"]["0"]["commit"] == saved["commits"][0]
    assert saved["command"].startswith("vidman data-efficiency --out . --tasks drawer-close-v3 --demos 2,4 --videos 0,3")
    md = (tmp_path / "results.md").read_text()
    assert "| VidMan co-train | 2 | 3 | 0 | 0.70 | **0.70** |" in md and "| image BC | 2 | 3 (its M = 0 runs) | 0 |" in md and (tmp_path / "efficiency.png").stat().st_size > 1000
    n = len(f.calls)
    eff.data_efficiency(tmp_path, cfg, Console(quiet=True))
    assert len(f.calls) == n  # resumed: nothing reruns
    eff.data_efficiency(tmp_path, _cfg(stage1_steps=10, stage2_steps=20, seeds=2), Console(quiet=True))
    assert len(f.of("closed")) == 24  # a second seed adds its runs alone
    with pytest.raises(InvalidInput, match="stage1_steps=10 there, 11 now"):
        eff.data_efficiency(tmp_path, _cfg(stage1_steps=11, stage2_steps=20), Console(quiet=True))


def test_a_lost_study_goes_on_from_its_committed_results(tmp_path, monkeypatch):
    f = _Fakes(monkeypatch)
    cfg = _cfg(stage1_steps=10, stage2_steps=20)
    eff.data_efficiency(tmp_path / "lost", cfg, Console(quiet=True))
    record = tmp_path / "lost" / "results.json"
    f.calls.clear()
    res = eff.data_efficiency(tmp_path / "new", _cfg(stage1_steps=10, stage2_steps=20, seeds=2), Console(quiet=True),
                              adopt=record)
    assert {c[0].split("/")[-1] for c in f.of("closed")} == {"seed1"} and len(f.of("closed")) == 12  # seed 0 adopted
    assert f.of("bc") == [("n2m0", 150.0, 8), ("n4m0", 150.0, 8)]  # seed 1's BC budget from its own vidman run
    rows = {(r["arm"], r["n"], r["m"]): r for r in res["rows"]}
    assert rows[("cotrain", 2, 3)]["seeds"] == [0, 1] and rows[("bc", 4, 3)]["seeds"] == [0, 1]
    saved = json.loads((tmp_path / "new" / "results.json").read_text())
    assert saved["runs"]["n2m3/cotrain"]["0"]["adopted"] and "adopted" not in saved["runs"]["n2m3/cotrain"]["1"]
    assert saved["runs"]["n2m3/cotrain"]["0"]["run"] == "runs/n2m3/cotrain/seed0"
    n = len(f.calls)
    eff.data_efficiency(tmp_path / "new", _cfg(stage1_steps=10, stage2_steps=20, seeds=2), Console(quiet=True),
                        adopt=record)
    assert len(f.calls) == n  # adopting again changes nothing
    with pytest.raises(InvalidInput, match="results.json holds runs of other settings: stage2_steps=20 there, 30 now"):
        eff.data_efficiency(tmp_path / "other", _cfg(stage1_steps=10, stage2_steps=30), Console(quiet=True), adopt=record)
    old = json.loads(record.read_text())
    old.pop("vae_scope")
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(InvalidInput, match="old.json: its runs' VAE was trained on 'the largest demo set'"):
        eff.data_efficiency(tmp_path / "other3", cfg, Console(quiet=True), adopt=tmp_path / "old.json")
    (tmp_path / "not.json").write_text("{}")
    with pytest.raises(InvalidInput, match="not.json is not a data-efficiency results.json"):
        eff.data_efficiency(tmp_path / "other2", cfg, Console(quiet=True), adopt=tmp_path / "not.json")


def test_a_study_split_by_n_across_two_processes_joins_into_one_table(tmp_path, monkeypatch):
    import shutil

    f = _Fakes(monkeypatch)
    eff.data_efficiency(tmp_path / "a", _cfg(stage1_steps=10, stage2_steps=20, demos=(2,)), Console(quiet=True))
    eff.data_efficiency(tmp_path / "b", _cfg(stage1_steps=10, stage2_steps=20, demos=(4,)), Console(quiet=True))
    for sub in ("runs", "stage1"):  # run.sh's header: the smaller N's runs and stage 1 moved into the largest N's OUT
        for d in (tmp_path / "a" / sub).iterdir():
            shutil.move(str(d), str(tmp_path / "b" / sub / d.name))
    n = len(f.calls)
    res = eff.data_efficiency(tmp_path / "b", _cfg(stage1_steps=10, stage2_steps=20), Console(quiet=True),
                              adopt=tmp_path / "a" / "results.json")
    assert len(f.calls) == n  # nothing reruns
    assert {(r["n"], r["m"]) for r in res["rows"]} == {(2, 0), (2, 3), (4, 0), (4, 3)}
    assert res["runs"]["n2m3/gpt"]["0"]["run"] == "runs/n2m3/gpt/seed0" and (tmp_path / "b" / "runs/n2m3/gpt/seed0").is_dir()
    with pytest.raises(InvalidInput, match="demos_per_task=2 there, 4 now"):  # the other way round: refused, by name
        eff.data_efficiency(tmp_path / "a", _cfg(stage1_steps=10, stage2_steps=20), Console(quiet=True))


def test_a_relative_study_directory_resumes_from_another_working_directory(tmp_path, monkeypatch):
    f = _Fakes(monkeypatch)
    cfg = _cfg(stage1_steps=10, stage2_steps=20, demos=(2,), videos=(0,))
    (tmp_path / "a").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    eff.data_efficiency("study", cfg, Console(quiet=True))
    done = json.loads((tmp_path / "a" / "study" / "phases.json").read_text())
    assert Path(done["n2m0/vidman/seed0: train"]["result"]["run"]).is_absolute()
    monkeypatch.chdir(tmp_path)
    n = len(f.calls)
    res = eff.data_efficiency("a/study", cfg, Console(quiet=True))
    assert len(f.calls) == n and res["runs"]["n2m0/bc"]["0"]["run"] == "runs/n2m0/bc/seed0"


def test_bad_study_settings_are_refused():
    with pytest.raises(InvalidInput, match="unknown arms \\['bcx'\\]"):
        _cfg(arms=("vidman", "bcx"))
    with pytest.raises(InvalidInput, match="the bc arm's budget is the vidman arm's wall-clock"):
        _cfg(arms=("bc",))
    assert _cfg(arms=("bc", "stage2_only", "vidman")).arms == ("vidman", "stage2_only", "bc")  # bc after its budget
    with pytest.raises(InvalidInput, match="--demos must be positive"):
        EfficiencyConfig([TASK], demos=(0,))


@pytest.mark.slow
def test_the_study_runs_for_real_at_a_tiny_budget(tmp_path):
    cfg = EfficiencyConfig([TASK], demos=(2,), videos=(0, 2), seeds=1, others=["drawer-open-v3"], others_per_task=2,
                           stage1_steps=2, stage2_steps=2, eval_episodes=1, shift_views=1, max_steps=120, vae_steps=20)
    res = eff.data_efficiency(tmp_path, cfg, Console(quiet=True))
    assert {(r["arm"], r["m"]) for r in res["rows"]} == {(a, m) for a in ("vidman", "stage2_only", "bc") for m in (0, 2)} | {
        ("cotrain", 2), ("gpt", 2)}
    run = json.loads((tmp_path / "runs" / "n2m2" / "cotrain" / "seed0" / "run.json").read_text())
    assert run["cotrain_data"] == [str((tmp_path / "data" / "videos2").resolve())]
    assert (tmp_path / "efficiency.png").exists()
