"""``vidman quickstart``: the whole method, end to end, on a CPU.

Phases (each recorded in ``OUT/phases.json`` when done, so a re-run resumes after the last completed
phase; training phases also resume from their checkpoints):
  1. collect scripted-expert demos of the target tasks, and extra tasks' videos for pretraining
  2. train the small VAE on the frames
  3. stage 1: video diffusion pretraining on all videos (targets + extra tasks, no actions needed)
  4. stage 2: action fine-tuning on the few target demos
  5. with ``--baseline``: the "no video pretraining" variant, stage 2 from scratch for the same total
     optimizer steps (stage-1 + stage-2 steps); re-running with ``--baseline`` adds only this
  6. offline metrics, video prediction, closed-loop evaluation on held-out configurations
  7. the HTML report, and a table in the terminal
"""

from __future__ import annotations

import json
import time
from dataclasses import MISSING, asdict, fields
from pathlib import Path

from vidman.config import WindowConfig
from vidman.errors import InvalidInput
from vidman.io import atomic_write_text, read_json, save_json
from vidman.pipelines.profiles import MT10_EXTRA, PROFILES, Profile, _expand, profile  # noqa: F401  (re-exported)
from vidman.training.configs import Stage1Config, Stage2Config, VAETrainConfig


class Phases:
    """Completed-phase record: a phase that finished is never redone."""

    def __init__(self, out: Path):
        self.path = out / "phases.json"
        self.done = read_json(self.path) if self.path.exists() else {}

    def run(self, name: str, fn, console):
        if name in self.done:
            console.print(f"[dim]✓ {name} (done earlier, {self.done[name]['seconds']:.0f} s)[/dim]")
            return self.done[name].get("result")
        console.rule(f"[bold]{name}")
        t0 = time.time()
        result = self.record(name, fn(), time.time() - t0)
        console.print(f"[green]✓ {name}[/green] in {self.done[name]['seconds']:.0f} s")
        return result

    def record(self, name: str, result, seconds: float = 0.0):
        """Mark ``name`` done with ``result`` (written at once)."""
        self.done[name] = {"seconds": seconds, "result": result}
        atomic_write_text(self.path, json.dumps(self.done, indent=2, default=str))
        return result


def write_profile(out: Path, budget: str, prof: Profile) -> None:
    """Record the budget in OUT/profile.json; refuse to resume a run made with different settings
    (its finished phases would be silently mixed with the new ones)."""
    path = out / "profile.json"
    now = json.loads(json.dumps({"budget": budget, **asdict(prof)}))  # tuples -> lists, as read back
    if path.exists():
        # a field added since that run was made (shift_views) counts as its default there
        defaults = json.loads(json.dumps({f.name: f.default for f in fields(Profile) if f.default is not MISSING}))
        before = {**defaults, **read_json(path)}
        changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
        if changed:
            raise InvalidInput(f"{out} holds a run with other settings ({path}): "
                             + ", ".join(f"{k}={before.get(k)!r} there, {now.get(k)!r} now" for k in changed)
                             + "; use a new --out directory (or delete that one)")
    atomic_write_text(path, json.dumps(now, indent=2))


def vae_config(prof: Profile) -> VAETrainConfig:
    """The VAE a profile trains on its target demos' frames."""
    return VAETrainConfig.resolve(image_size=prof.size, steps=prof.vae_steps, batch_size=prof.vae_batch_size,
                                  lr=prof.vae_lr, seed=prof.seed)


def stage_configs(prof: Profile) -> dict:
    """The quickstart's runs: stage 1, stage 2 from it, and the from-scratch baseline (stage 2 for the
    same total optimizer steps)."""
    s2 = dict(batch_size=prof.batch_size, seed=prof.seed, wrist_cameras=prof.wrist_cameras, ckpt_every=250,
              shift_views=prof.shift_views, shift_pad=prof.shift_pad)
    return {"stage1": Stage1Config.resolve(prof.preset, steps=prof.stage1_steps, batch_size=prof.batch_size, seed=prof.seed,
                                           window=WindowConfig(cameras=prof.cameras), ckpt_every=250,
                                           prediction_type=prof.stage1_prediction_type, residual=prof.stage1_residual,
                                           shift_views=prof.shift_views, shift_pad=prof.shift_pad),  # views in both stages
            "stage2": Stage2Config.resolve(prof.preset, steps=prof.stage2_steps, **s2),
            "stage2_scratch": Stage2Config.resolve(prof.preset, steps=prof.stage1_steps + prof.stage2_steps,
                                                   cameras=prof.cameras, **s2)}


def prepare_data(out: Path, prof: Profile, phases: Phases, console, workers: int = 2):
    """Phases shared by quickstart and ablate: target demos, extra pretraining videos, the VAE.

    Returns (target task names, target dataset root, every video dataset root for stage 1)."""
    from vidman.training.vae import train_vae_on_dataset
    from vidman.sim.collect import CollectConfig, collect_metaworld

    targets = _expand(prof.tasks)
    extra = [t for t in _expand(prof.pretrain_tasks) if t not in targets]
    tgt, pre = out / "data" / "target", out / "data" / "pretrain"
    phases.run("collect target demos", lambda: collect_metaworld(CollectConfig(
        targets, prof.demos_per_task, (*prof.cameras, *prof.wrist_cameras), prof.size, prof.seed, workers=workers,
        max_steps=prof.max_steps), tgt), console)
    if extra:
        phases.run("collect pretraining videos", lambda: collect_metaworld(CollectConfig(
            extra, prof.pretrain_episodes_per_task, prof.cameras, prof.size, prof.seed + 1, workers=workers,
            max_steps=prof.max_steps), pre), console)
    phases.run("train VAE", lambda: train_vae_on_dataset(str(tgt), str(out / "vae"), vae_config(prof)), console)
    return targets, tgt, [str(tgt)] + ([str(pre)] if extra else [])


def quickstart(out: str = "vidman_quickstart", budget: str = "quick", workers: int = 2, baseline: bool = False) -> dict:
    from rich.console import Console

    from vidman.evaluation.report import build_report
    from vidman.evaluation.runs import EvalConfig, PredictConfig, eval_metaworld, eval_offline, predict_video
    from vidman.training.stages import finetune, pretrain

    console = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    prof = profile(budget)
    write_profile(out, budget, prof)
    phases = Phases(out)
    t_start = time.time()
    cfgs = stage_configs(prof)
    targets, tgt, video_data = prepare_data(out, prof, phases, console, workers)
    phases.run("stage 1: video pretraining", lambda: str(pretrain(
        video_data, out / "stage1", cfgs["stage1"], vae=str(out / "vae"))), console)
    phases.run("stage 2: action fine-tuning", lambda: str(finetune(
        [str(tgt)], out / "stage2", cfgs["stage2"], init=str(out / "stage1"))), console)
    runs = {"VidMan (two-stage)": out / "stage2"}
    if baseline:
        phases.run("baseline: no video pretraining", lambda: str(finetune(
            [str(tgt)], out / "stage2_scratch", cfgs["stage2_scratch"], vae=str(out / "vae"))), console)
        runs["no video pretraining"] = out / "stage2_scratch"
    phases.run("video prediction", lambda: predict_video(str(out / "stage1"), str(tgt), PredictConfig(seed=prof.seed)), console)
    for label, run in runs.items():
        phases.run(f"offline metrics: {label}", lambda run=run: _offline_summary(eval_offline(str(run), seed=prof.seed)), console)
        phases.run(f"closed-loop eval: {label}", lambda run=run: _eval_summary(eval_metaworld(
            str(run), EvalConfig(",".join(targets), prof.eval_episodes, prof.seed, workers, prof.max_steps))), console)
    compare = {k: str(v) for k, v in runs.items() if v != out / "stage2"}
    report = build_report(out / "stage2", compare=compare or None)
    total = time.time() - t_start
    summary = {"budget": budget, "seconds": total, "report": str(report),
               "runs": {k: phases.done.get(f"closed-loop eval: {k}", {}).get("result") for k in runs},
               "offline": {k: phases.done.get(f"offline metrics: {k}", {}).get("result") for k in runs},
               "video": phases.done.get("video prediction", {}).get("result"),
               "phase_seconds": {k: v["seconds"] for k, v in phases.done.items()}}
    save_json(out / "summary.json", summary)
    _print_table(console, summary, targets)
    return summary


def _eval_summary(res: dict) -> dict:
    return {"mean_success": res["mean_success"], "tasks": {t: v["success_rate"] for t, v in res["tasks"].items()}}


def _offline_summary(res: dict) -> dict:
    keep = ("mse", "xyz_accuracy", "angle_accuracy", "gripper_accuracy")
    return {**{k: res.get(k) for k in keep}, "baseline_mean_action_mse": res["baseline_mean_action"].get("mse")}


def _print_table(console, summary: dict, tasks: list[str]) -> None:
    from rich.table import Table

    t = Table(title=f"vidman quickstart ({summary['budget']}): closed-loop success on held-out configurations")
    t.add_column("run")
    for task in tasks:
        t.add_column(task.removesuffix("-v3"), justify="right")
    t.add_column("mean", justify="right", style="bold")
    t.add_column("offline MSE", justify="right")
    for label, res in summary["runs"].items():
        if not res:
            continue
        off = summary["offline"].get(label) or {}
        t.add_row(label, *[f"{res['tasks'].get(task, float('nan')):.2f}" for task in tasks], f"{res['mean_success']:.2f}",
                  f"{off.get('mse', float('nan')):.3f}")
    console.print(t)
    v = summary.get("video") or {}
    if v:
        console.print(f"video prediction PSNR {v.get('psnr'):.2f} dB vs copy-last-frame {v.get('psnr_copy_last_frame'):.2f} dB")
    console.print(f"total time {summary['seconds'] / 60:.1f} min; report: {summary['report']}")
