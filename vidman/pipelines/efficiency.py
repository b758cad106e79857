"""``vidman data-efficiency``: where video pretraining should pay (issue #29): few labelled demos and
many action-free videos of the target tasks.

A cell is (N labelled demos a target task, M action-free videos a target task, from configurations
that are neither the demos' nor the evaluation's). Arms (``ARMS``):
  vidman       stage 1 on every video (the N demos', the M videos, the other MT50 tasks'), stage 2 on the N demos
  cotrain      the same stage 1; stage 2 also takes the video loss on the M videos (``finetune(cotrain=...)``)
  gpt          VidMan-GPT (``models/gpt.py``): a next-frame stage 1 on the same videos, the same stage 2
  stage2_only  stage 2 from scratch on the N demos, for stage-1 + stage-2 optimizer steps
  bc           image BC with the same shifted views, at the wall-clock of the same seed's vidman arm
The VidMan arms take the same stage-2 steps. stage2_only and bc see no video, so they are trained once
per N and reported in every M row. The frame VAE is trained per N on that N's labelled demos alone
(``VAE_SCOPE``), so no arm's tokenizer has seen a frame its cell does not hold; the one VAE on the largest
demo set that came before gave the N = 3 arms a tokenizer that had seen 7 more demos a task. Every arm is
scored by closed-loop success on the same held-out configurations (those of the demos' collection).

Layout (every step a phase of OUT/phases.json, skipped when done; training resumes from checkpoints):
  OUT/data/demos{N}, OUT/data/videos{M} (video only), OUT/data/others  the collections
  OUT/vae/n{N}                                     the frame VAE of the N cells, on the N demos' frames alone
  OUT/stage1/n{N}m{M}[-gpt]/seed{k}                stage-1 runs
  OUT/runs/n{N}m{M}/{arm}/seed{k}                  stage-2 and BC runs (stage2_only, bc: under m0 ... of the first M)
  OUT/results.{json,md}, OUT/efficiency.png        the table and the plot (success against N, a line an arm and M)

``--adopt RESULTS`` takes the scored runs of an earlier study's results.json (same settings) as done, so
a study whose directory was lost goes on from its committed record instead of redoing them; such runs
are marked ``"adopted": true`` (their run directories are not in OUT), and the runs trained after them
use this directory's own collections and VAE.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

from vidman.errors import InvalidInput
from vidman.evaluation.runs import EvalConfig, eval_metaworld
from vidman.evaluation.tables import fmt, mean_std
from vidman.io import atomic_write_text, read_json, save_json
from vidman.pipelines.ablate import _train_seconds, bc_config, stage1_config, stage2_config
from vidman.pipelines.ablation_axes import VARIANTS
from vidman.pipelines.profiles import ARMS, VIDEO_FREE, EfficiencyConfig  # noqa: F401  (re-exported)
from vidman.pipelines.quickstart import Phases, _eval_summary, _expand, vae_config, write_profile

LABELS = {"vidman": "VidMan (two-stage)", "cotrain": "VidMan co-train", "gpt": "VidMan-GPT",
          "stage2_only": "stage 2 from scratch", "bc": "image BC"}
DEMO_SEED, OTHERS_SEED, VIDEO_SEED = 0, 1, 2  # collection seeds: disjoint configurations (sim.metaworld.split_configs)

def cell(n: int, m: int) -> str:
    return f"n{n}m{m}"


class Study:
    """One study directory: its collections, VAE and runs (``EfficiencyConfig``)."""

    def __init__(self, out: str | Path, cfg: EfficiencyConfig, console):
        from vidman.runs import code_version

        self.out, self.cfg, self.console = Path(out).resolve(), cfg, console  # runs named absolute: resumable from any cwd
        self.commit = code_version()  # the code this process runs: each run records it (a resumed study may mix)
        self.out.mkdir(parents=True, exist_ok=True)
        write_profile(self.out, "data-efficiency", self.profile_record())
        self.phases = Phases(self.out)

    def profile_record(self):
        """What a resumed study must share with this one (``write_profile`` refuses other settings)."""
        c = self.cfg
        return dataclasses.replace(c.profile(max(c.demos)), demos_per_task=max(c.demos))

    # -- data --------------------------------------------------------------------------------------
    def collect(self, name: str, tasks: list[str], episodes: int, seed: int, cameras: tuple[str, ...],
                video_only: bool = False) -> Path:
        from vidman.sim.collect import CollectConfig, collect_metaworld

        root = self.out / "data" / name
        self.phases.run(f"collect {name}", lambda: collect_metaworld(CollectConfig(
            tasks, episodes, cameras, 64, seed, workers=self.cfg.workers, max_steps=self.cfg.max_steps,
            video_only=video_only), root), self.console)
        return root

    def demos(self, n: int) -> Path:
        """N demos a task (seed 0: the first N of any larger set), with the wrist camera."""
        return self.collect(f"demos{n}", self.cfg.tasks, n, DEMO_SEED, ("corner", "gripperPOV"))

    def videos(self, m: int) -> Path | None:
        """M action-free videos a target task, on configurations of another seed (the first M of any larger set)."""
        return self.collect(f"videos{m}", self.cfg.tasks, m, VIDEO_SEED, ("corner",), video_only=True) if m else None

    def others(self) -> Path | None:
        extra = [t for t in _expand(self.cfg.others) if t not in self.cfg.tasks]
        return self.collect("others", extra, self.cfg.others_per_task, OTHERS_SEED, ("corner",)) if extra else None

    def vae(self, n: int) -> Path:
        """The frame VAE of the N cells, trained on the N demos' frames alone (``VAE_SCOPE``)."""
        from vidman.training.vae import train_vae_on_dataset

        root, vae = self.demos(n), self.out / "vae" / f"n{n}"
        self.phases.run(f"train VAE n{n}", lambda: train_vae_on_dataset(str(root), str(vae),
                                                                        vae_config(self.cfg.profile(1))), self.console)
        return vae

    # -- runs --------------------------------------------------------------------------------------
    def run_dir(self, n: int, m: int, arm: str, seed: int) -> Path:
        return self.out / "runs" / cell(n, m) / arm / f"seed{seed}"

    def stage1(self, n: int, m: int, arm: str, seed: int) -> tuple[Path, float]:
        from vidman.training.stages import pretrain

        v = VARIANTS["gpt" if arm == "gpt" else "vidman"]
        s1 = self.out / "stage1" / (cell(n, m) + ("-gpt" if arm == "gpt" else "")) / f"seed{seed}"
        data = [str(p) for p in (self.demos(n), self.videos(m), self.others()) if p is not None]
        cfg = stage1_config(v, self.cfg.profile(n), seed)
        self.phases.run(f"stage 1 {s1.parent.name}/seed{seed}", lambda: str(pretrain(data, s1, cfg, vae=str(self.vae(n)))),
                        self.console)
        return s1, _train_seconds(s1)

    def _train(self, n: int, m: int, arm: str, seed: int) -> dict:
        """Train one arm of one cell and seed; {"run", "seconds", "stage1_seconds"}."""
        from vidman.training.bc import train_bc
        from vidman.training.stages import finetune

        prof, run, demos = self.cfg.profile(n), self.run_dir(n, m, arm, seed), str(self.demos(n))
        if arm == "bc":
            ref = self.phases.done[f"{cell(n, m)}/vidman/seed{seed}: train"]["result"]
            train_bc([demos], run, bc_config(VARIANTS["bc"], prof, seed, seconds=ref["seconds"]))
            return {"run": str(run), "seconds": _train_seconds(run), "stage1_seconds": 0.0}
        if arm == "stage2_only":
            finetune([demos], run, stage2_config(VARIANTS["stage2_only"], prof, seed), vae=str(self.vae(n)))
            return {"run": str(run), "seconds": _train_seconds(run), "stage1_seconds": 0.0}
        s1, s1_seconds = self.stage1(n, m, arm, seed)
        videos = self.videos(m) if arm == "cotrain" else None
        finetune([demos], run, stage2_config(VARIANTS[arm], prof, seed), init=str(s1),
                 cotrain=[str(videos)] if videos else None)
        return {"run": str(run), "seconds": s1_seconds + _train_seconds(run), "stage1_seconds": s1_seconds}

    def score(self, n: int, m: int, arm: str, seed: int) -> dict:
        tag = f"{cell(n, m)}/{arm}/seed{seed}"
        trained = self.phases.run(f"{tag}: train", lambda: self.train(n, m, arm, seed), self.console)
        closed = self.phases.run(f"{tag}: closed loop", lambda: _eval_summary(eval_metaworld(trained["run"], EvalConfig(
            ",".join(self.cfg.tasks), self.cfg.eval_episodes, seed, self.cfg.workers, self.cfg.max_steps,
            videos_per_task=1))), self.console)
        return {**trained, "closed_loop": closed}

    def train(self, n: int, m: int, arm: str, seed: int) -> dict:
        return {**self._train(n, m, arm, seed), "commit": self.commit}

    def adopt(self, results_json: str | Path) -> list[str]:
        """Take the scored runs of an earlier study's results.json as done (see the module's docstring);
        refuse one made with other settings. Returns the tags adopted (runs already done here are kept)."""
        path = Path(results_json)
        rec = read_json(path)
        if "config" not in rec or "runs" not in rec:
            raise InvalidInput(f"{path} is not a data-efficiency results.json (it has no 'config' and 'runs')")
        if rec.get("vae_scope") != VAE_SCOPE:
            raise InvalidInput(f"{path}: its runs' VAE was trained on {rec.get('vae_scope', 'the largest demo set')!r}, "
                               f"this study's on {VAE_SCOPE!r}; such runs cannot be adopted")
        mine, theirs = json.loads(json.dumps(dataclasses.asdict(self.cfg))), rec["config"]  # tuples -> lists, as read back
        changed = [k for k in ADOPT_MUST_MATCH if theirs.get(k) != mine[k]]
        if changed:
            raise InvalidInput(f"{path} holds runs of other settings: "
                               + ", ".join(f"{k}={theirs.get(k)!r} there, {mine[k]!r} now" for k in changed))
        adopted = []
        for by_seed in rec["runs"].values():
            for r in by_seed.values():
                tag = r["run"].removeprefix("runs/")  # n{N}m{M}/{arm}/seed{k}: a video-free arm's run once, under its own M
                if f"{tag}: closed loop" in self.phases.done or f"{tag}: train" in self.phases.done:
                    continue
                trained = {k: v for k, v in r.items() if k != "closed_loop"}
                self.phases.record(f"{tag}: train", {**trained, "run": str(self.out / r["run"]), "adopted": True})
                self.phases.record(f"{tag}: closed loop", r["closed_loop"])
                adopted.append(tag)
        return sorted(adopted)


VAE_SCOPE = "the cell's N labelled demos"  # the frames each cell's VAE trains on (results.json's "vae_scope")
# what an adopted run must share with this study (seeds, arms and workers may differ)
ADOPT_MUST_MATCH = ("tasks", "others", "others_per_task", "stage1_steps", "stage2_steps", "eval_episodes",
                    "shift_views", "shift_pad", "max_steps", "vae_steps")


def command_of(cfg: EfficiencyConfig) -> str:
    """The CLI line that runs ``cfg`` (the output directory as "."; results.json lies in it)."""
    ints = lambda xs: ",".join(map(str, xs))  # noqa: E731
    return (f"vidman data-efficiency --out . --tasks {','.join(cfg.tasks)} --demos {ints(cfg.demos)} --videos "
            f"{ints(cfg.videos)} --arms {','.join(cfg.arms)} --seeds {cfg.seeds} --first-seed {cfg.first_seed} "
            f"--stage1-steps {cfg.stage1_steps} --stage2-steps {cfg.stage2_steps} --eval-episodes {cfg.eval_episodes} "
            f"--shift-views {cfg.shift_views} --shift-pad {cfg.shift_pad} --workers {cfg.workers}")


def data_efficiency(out: str | Path, cfg: EfficiencyConfig, console=None, adopt: str | Path | None = None) -> dict:
    """Run (or resume) the study; write OUT/results.{json,md} and OUT/efficiency.png after every scored run,
    so a study stopped part-way has its table so far. ``adopt``: an earlier study's results.json whose
    scored runs count as done (``Study.adopt``)."""
    from rich.console import Console

    console = console or Console()
    command = command_of(cfg)
    study = Study(out, cfg, console)
    if adopt:
        tags = study.adopt(adopt)
        console.print(f"adopted {len(tags)} scored runs from {adopt}: {', '.join(tags) or 'none new'}")
    t0 = time.time()
    results = None
    for seed in range(cfg.first_seed, cfg.first_seed + cfg.seeds):
        for n, m, arm in cfg.cells():
            study.score(n, m, arm, seed)
            results = write_study_results(study, command, time.time() - t0)
    console.print(render_efficiency(results))
    return results


# -- results -------------------------------------------------------------------------------------
def collect_records(study: Study) -> dict:
    """{(n, m, arm): {seed: record}} of every scored run, the video-free arms under every M."""
    done, cfg = study.phases.done, study.cfg
    out: dict[tuple[int, int, str], dict[int, dict]] = {}
    for n in cfg.demos:
        for m in cfg.videos:
            for arm in cfg.arms:
                src = cfg.videos[0] if arm in VIDEO_FREE else m
                for seed in range(cfg.first_seed, cfg.first_seed + cfg.seeds):
                    tag = f"{cell(n, src)}/{arm}/seed{seed}"
                    if f"{tag}: closed loop" in done:
                        trained = done[f"{tag}: train"]["result"]
                        out.setdefault((n, m, arm), {})[seed] = {  # the run's path relative to the study: no machine path
                            **trained, "run": os.path.relpath(trained["run"], study.out),
                            "closed_loop": done[f"{tag}: closed loop"]["result"]}
    return out


def summarize_efficiency(records: dict, tasks: list[str]) -> list[dict]:
    rows = []
    for (n, m, arm), by_seed in records.items():
        seeds = sorted(by_seed)
        per_task = {t: mean_std([by_seed[s]["closed_loop"]["tasks"][t] for s in seeds]) for t in tasks}
        rows.append({"arm": arm, "n": n, "m": m, "seeds": seeds, "mean": mean_std([by_seed[s]["closed_loop"]["mean_success"]
                                                                                     for s in seeds]),
                     "tasks": per_task, "train_minutes": mean_std([by_seed[s]["seconds"] / 60 for s in seeds]),
                     "stage1_minutes": mean_std([by_seed[s]["stage1_seconds"] / 60 for s in seeds])})
    return sorted(rows, key=lambda r: (r["n"], r["m"], ARMS.index(r["arm"])))


def write_study_results(study: Study, command: str, seconds: float) -> dict:
    from vidman.pipelines.ablate import machine_info

    cfg = study.cfg
    records = collect_records(study)
    results = {"study": "data efficiency (issue #29)", "config": dataclasses.asdict(cfg), "command": command,
               "vae_scope": VAE_SCOPE,
               "machine": machine_info(), "seconds_this_process": seconds,
               "commits": sorted({r.get("commit", "unknown") for by_seed in records.values() for r in by_seed.values()}),
               "rows": summarize_efficiency(records, cfg.tasks),
               "runs": {f"{cell(n, m)}/{arm}": {str(k): v for k, v in by_seed.items()} for (n, m, arm), by_seed in records.items()}}
    save_json(study.out / "results.json", results)
    atomic_write_text(study.out / "results.md", render_efficiency(results))
    if results["rows"]:
        plot_efficiency(results, study.out / "efficiency.png")
    return results


def render_efficiency(results: dict) -> str:
    tasks = results["config"]["tasks"]
    head = ("| arm | N | M | seeds | " + " | ".join(t.removesuffix("-v3") for t in tasks)
            + " | mean | training min (stage 1) |\n|" + "---|" * (len(tasks) + 6) + "\n")
    first_m = results["config"]["videos"][0]
    m_cell = lambda r: f"{r['m']} (its M = {first_m} runs)" if _repeated(r, results) else r["m"]  # noqa: E731
    lines = [f"| {LABELS[r['arm']]} | {r['n']} | {m_cell(r)} | {','.join(map(str, r['seeds']))} | "
             + " | ".join(fmt(r["tasks"][t]) for t in tasks)
             + f" | **{fmt(r['mean'])}** | {fmt(r['train_minutes'], 0)} ({fmt(r['stage1_minutes'], 0)}) |" for r in results["rows"]]
    eps = results["config"]["eval_episodes"]
    return (f"Closed-loop success, mean ± population std over seeds, {eps} held-out episodes a task and seed "
            f"(`{results['command']}`; vidman {', '.join(results['commits'])})\n\n" + head + "\n".join(lines) + "\n")


def _repeated(row: dict, results: dict) -> bool:
    """A video-free arm's row under an M other than the first: the same runs as its first-M row."""
    return row["arm"] in VIDEO_FREE and row["m"] != results["config"]["videos"][0]


def plot_efficiency(results: dict, out_png: str | Path) -> Path:
    """Success against N, one line an arm and M (error bars: std over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vidman.evaluation.plots import _finish

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    lines: dict[tuple[str, int], list] = {}
    for r in results["rows"]:  # a video-free arm's rows repeat under every M: drawn once
        if r["mean"] is not None and not _repeated(r, results):
            lines.setdefault((r["arm"], r["m"]), []).append((r["n"], r["mean"][0], r["mean"][1]))
    ns = sorted({r["n"] for r in results["rows"]})
    step = 0.025 * (ns[-1] - ns[0] if len(ns) > 1 else 4)  # lines set a little apart at each N, so none hides another
    for i, ((arm, m), pts) in enumerate(sorted(lines.items(), key=lambda kv: (ARMS.index(kv[0][0]), kv[0][1]))):
        pts.sort()
        label = LABELS[arm] + ("" if arm in VIDEO_FREE else f", M = {m}")
        dx = (i - (len(lines) - 1) / 2) * step
        ax.errorbar([p[0] + dx for p in pts], [p[1] for p in pts], yerr=[p[2] for p in pts], marker="o", capsize=3,
                    linestyle="-" if arm in VIDEO_FREE or m else "--", label=label)
    ax.set_xlabel("labelled demos a task (N)")
    ax.set_ylabel("closed-loop success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xticks(ns)
    ax.legend(fontsize=7)
    ax.set_title(f"data efficiency: {len(results['config']['tasks'])} Meta-World tasks")
    return _finish(fig, out_png)
