"""``vidman ablate``: the paper's ablation table (docs/METHOD.md section 2) at small CPU scale.

Every variant trains on the same data (few demos of hard target tasks; stage 1 also sees videos of
many other tasks) with the same profile, and is scored by closed-loop success on held-out
configurations and by Octo's offline metrics on held-out episodes. The table is written beside the
paper's CALVIN / Bridge numbers to ``OUT/results.{md,html,json}``.

Layout:
  OUT/data/{target,pretrain}     the collected datasets (shared by every variant and seed)
  OUT/vae                        the frame VAE (shared)
  OUT/stage1/m{m}n{n}s{s}[-gpt]/seed{k}  stage-1 runs, one per window (and backbone), shared by the variants using it
  OUT/runs/<variant>/seed{k}     each variant's stage-2 (or BC) run, with offline.json and eval/
  OUT/phases.json                done-record: a finished phase is skipped on re-run (``Phases``)

The variants and the table's axes: ``pipelines.ablation_axes``; the paper's numbers:
``evaluation.paper``; the result tables: ``evaluation.tables``.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

from vidman.config import WindowConfig
from vidman.errors import InvalidInput, MissingInput
from vidman.evaluation.runs import EvalConfig, eval_metaworld, eval_offline
from vidman.evaluation.tables import render_markdown, summarize, write_results
from vidman.io import read_json
from vidman.pipelines.ablation_axes import VARIANTS, Variant, paper_axes, resolve_variants
from vidman.pipelines.profiles import ABLATE_PROFILES, Profile, ablate_profile  # noqa: F401  (re-exported)
from vidman.pipelines.quickstart import Phases, _eval_summary, _expand, _offline_summary, prepare_data, write_profile
from vidman.runs import read_run
from vidman.training.configs import BCTrainConfig, Stage1Config, Stage2Config, check_shifts
from vidman.training.stages import finetune, pretrain

CKPT_EVERY = 250  # stage-2 and BC checkpoints: the points of the learning curves (``vidman curves``)
KEEP_CHECKPOINTS = 1000  # keep them all
AUGMENTED = ["both VidMan stages (stage 2 from scratch too)", "the BC baseline"]  # what a profile's shifted views serve


def window_of(v: Variant, prof: Profile) -> WindowConfig:
    m, n, s = v.window
    return WindowConfig(history=m, future=n, interval=s, cameras=prof.cameras)


def stage1_tag(v: Variant) -> str:
    """The name of a variant's stage-1 run: its window, and its backbone unless STDiT's (``m2n2s3``, ``m2n2s3-gpt``)."""
    m, n, s = v.window
    return f"m{m}n{n}s{s}" + ("" if v.backbone == "stdit" else f"-{v.backbone}")


def stage1_dir(out: Path, v: Variant, seed: int) -> Path:
    return Path(out) / "stage1" / stage1_tag(v) / f"seed{seed}"


def run_dir(out: Path, name: str, seed: int) -> Path:
    return Path(out) / "runs" / name / f"seed{seed}"


def stage1_config(v: Variant, prof: Profile, seed: int) -> Stage1Config | None:
    """The variant's stage 1; None = no stage 1. A profile's shifted views serve stage 1 too: views in both
    stages scored at least as well as views in stage 2 alone at every checkpoint measured (docs/results/stage2.md,
    "Shifted views in stage 1 too")."""
    if v.kind != "two_stage":
        return None
    return Stage1Config.resolve(prof.preset, steps=prof.stage1_steps, batch_size=prof.batch_size, seed=seed,
                                window=window_of(v, prof), ckpt_every=250, prediction_type=prof.stage1_prediction_type,
                                residual=prof.stage1_residual, shift_views=prof.shift_views, shift_pad=prof.shift_pad,
                                backbone=v.backbone, val_every=prof.val_every)


def stage2_config(v: Variant, prof: Profile, seed: int) -> Stage2Config | None:
    """The variant's stage 2; None = not a VidMan run. Stage 2 only trains for stage 1 + stage 2 steps,
    so both arms take the same optimizer steps; from a stage-1 run the window is stage 1's."""
    if v.kind == "bc":
        return None
    kw = dict(batch_size=prof.batch_size, seed=seed, wrist_cameras=prof.wrist_cameras, ckpt_every=CKPT_EVERY,
              keep_checkpoints=KEEP_CHECKPOINTS, shift_views=prof.shift_views, shift_pad=prof.shift_pad,
              val_every=prof.val_every, **v.finetune)
    if v.kind == "stage2_only":
        m, n, s = v.window
        return Stage2Config.resolve(prof.preset, steps=prof.stage1_steps + prof.stage2_steps, history=m, future=n,
                                    interval=s, cameras=prof.cameras, **kw)
    return Stage2Config.resolve(prof.preset, steps=prof.stage2_steps, **kw)


# -- running -------------------------------------------------------------------------------------

def bc_config(v: Variant, prof: Profile, seed: int, seconds: float | None = None, steps: int | None = None) -> BCTrainConfig:
    """The image-BC run of the variant's window (the m history frames of every camera, wrist cameras
    included), for a wall-clock budget of ``seconds`` (VidMan's) or a fixed number of ``steps``."""
    m, n, s = v.window
    window = WindowConfig(history=m, future=n, interval=s, cameras=prof.cameras, wrist_cameras=prof.wrist_cameras)
    return BCTrainConfig.resolve(window=window, image_size=prof.size, seconds=seconds, steps=steps,
                                 batch_size=prof.batch_size, seed=seed, ckpt_every=CKPT_EVERY,
                                 keep_checkpoints=KEEP_CHECKPOINTS, shift_views=prof.shift_views, shift_pad=prof.shift_pad,
                                 val_every=prof.val_every)


def _train_seconds(run: Path) -> float:
    path = Path(run) / "train_result.json"
    if not path.exists():
        raise MissingInput(f"{path}: the run has no train_result.json; did its training finish?")
    return float(read_json(path)["seconds"])


def _train_variant(v: Variant, prof: Profile, seed: int, out: Path, phases: Phases, console, video_data: list[str],
                   target: str) -> dict:
    """Train one variant (its stage 1 first when needed); returns {"run", "seconds"}."""
    from vidman.training.bc import train_bc

    run, vae = run_dir(out, v.name, seed), out / "vae"
    if v.kind == "bc":
        ref = phases.done.get(f"vidman/seed{seed}: train", {}).get("result")
        if not ref:
            raise RuntimeError(f"bc/seed{seed}: the vidman run of this seed must be trained first (its wall-clock is the budget)")
        train_bc([target], run, bc_config(v, prof, seed, seconds=ref["seconds"]))
        return {"run": str(run), "seconds": _train_seconds(run)}
    seconds = 0.0
    s1 = None
    s1_cfg = stage1_config(v, prof, seed)
    if s1_cfg is not None:
        s1 = stage1_dir(out, v, seed)
        phases.run(f"stage 1 {stage1_tag(v)}/seed{seed}", lambda: str(pretrain(video_data, s1, s1_cfg, vae=str(vae))), console)
        seconds += _train_seconds(s1)
    finetune([target], run, stage2_config(v, prof, seed), **({"init": str(s1)} if s1 else {"vae": str(vae)}))
    return {"run": str(run), "seconds": seconds + _train_seconds(run)}


def run_variant(v: Variant, prof: Profile, seed: int, out: Path, phases: Phases, console, video_data: list[str],
                target: str, targets: list[str], workers: int) -> dict:
    """Train and score one (variant, seed); every step is a phase, skipped when done earlier."""
    tag = f"{v.name}/seed{seed}"
    trained = phases.run(f"{tag}: train", lambda: _train_variant(v, prof, seed, out, phases, console, video_data, target),
                         console)
    run = trained["run"]
    # VidMan and BC runs alike: the evaluation loads whichever policy the run's model directory records
    offline = phases.run(f"{tag}: offline", lambda: _offline_summary(eval_offline(run, seed=seed)), console)
    closed = None
    if v.closed_loop:
        closed = phases.run(f"{tag}: closed loop", lambda: _eval_summary(eval_metaworld(
            run, EvalConfig(",".join(targets), prof.eval_episodes, seed, workers, prof.max_steps))), console)
    return {"seconds": trained["seconds"], "offline": offline, "closed_loop": closed, "commit": _run_commit(run)}


def _run_commit(run: str | Path) -> str:
    """The code a run trained at (its run.json's code_version); "unknown" where the run has no run.json."""
    try:
        return read_run(run).get("code_version", "unknown")
    except MissingInput:
        return "unknown"


def ablate(out: str = "vidman_ablate", budget: str = "ablate", variants: list[str] | None = None, seeds: int = 1,
           workers: int = 2, first_seed: int = 0, shift_views: int = 0, shift_pad: int = 4) -> dict:
    """Run the ablation variants (None = all) for ``seeds`` seeds on one dataset; write OUT/results.{md,html,json}.
    ``shift_views`` / ``shift_pad``: image augmentation by shifted views, for VidMan's two stages and BC alike.

    Re-running resumes: finished phases are skipped and training resumes from its checkpoints."""
    from rich.console import Console

    names = resolve_variants(variants)
    if seeds < 1:
        raise InvalidInput(f"--seeds must be >= 1, got {seeds}")
    base = ablate_profile(budget)  # without views the pad means nothing: recorded as the default, so it never differs
    prof = dataclasses.replace(base, shift_views=shift_views, shift_pad=shift_pad if shift_views else base.shift_pad)
    check_shifts(prof)  # before anything is recorded or collected
    console = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_profile(out, budget, prof)
    phases = Phases(out)
    t_start = time.time()
    targets, tgt, video_data = prepare_data(out, prof, phases, console, workers)
    extra = [t for t in _expand(prof.pretrain_tasks) if t not in targets]
    records: dict[str, dict[int, dict]] = {}
    seed_list = [prof.seed + first_seed + k for k in range(seeds)]  # --first-seed: run seeds apart, in parallel
    for seed in seed_list:
        for name in names:
            records.setdefault(name, {})[seed] = run_variant(VARIANTS[name], prof, seed, out, phases, console, video_data,
                                                             str(tgt), targets, workers)
    summary = summarize(records)
    # the record names no machine path: the output directory is "." (where results.json lies), the program "vidman"
    command = (f"vidman ablate --out . --budget {budget} --seeds {seeds} --workers {workers}"
               + (f" --first-seed {first_seed}" if first_seed else "")
               + (f" --variants {','.join(variants)}" if variants else "")
               + (f" --shift-views {shift_views} --shift-pad {shift_pad}" if shift_views else ""))
    results = {"budget": budget, "profile": asdict(prof), "tasks": targets, "pretrain_tasks": extra,
               "seeds": seed_list, "variants": summary, "runs": records,
               "commits": sorted({r["commit"] for by_seed in records.values() for r in by_seed.values()}),
               **({"augmented": AUGMENTED} if prof.shift_views else {}),
               "command": command, "argv": _portable_argv(sys.argv, out), "machine": machine_info(),
               "seconds": time.time() - t_start,
               # a resumed run's own wall time says little: the sum of every phase's recorded time does
               "phase_seconds": float(sum(v["seconds"] for v in phases.done.values())), "paper": paper_axes()}
    write_results(out, results)
    console.print(render_markdown(results))
    return results


def _portable_argv(argv: list[str], out: Path) -> list[str]:
    """The command line as run, with the program as "vidman" and the output directory as "."."""
    outs = {str(out), str(out.resolve())}
    return ["vidman", *("." if a in outs else a for a in argv[1:])]


def machine_info() -> dict:
    import torch

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "python": platform.python_version(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
