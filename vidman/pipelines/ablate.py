"""``vidman ablate``: the paper's ablation table (docs/METHOD.md section 2) at small CPU scale.

Every variant trains on the same data (few demos of hard target tasks; stage 1 also sees videos of
many other tasks) with the same profile, and is scored by closed-loop success on held-out
configurations and by Octo's offline metrics on held-out episodes. The table is written beside the
paper's CALVIN / Bridge numbers to ``OUT/results.{md,html,json}``.

Layout:
  OUT/data/{target,pretrain}     the collected datasets (shared by every variant and seed)
  OUT/vae                        the frame VAE (shared)
  OUT/stage1/m{m}n{n}s{s}/seed{k}  stage-1 runs, one per window, shared by the variants using it
  OUT/runs/<variant>/seed{k}     each variant's stage-2 (or BC) run, with offline.json and eval/
  OUT/phases.json                done-record: a finished phase is skipped on re-run (``Phases``)

Ablation axes and what each variant changes (``VARIANTS``): two-stage vs stage-2-only; action-only
vs co-train; adapter vs no adapter vs frozen backbone; pure-noise vs zeros vs clean future latents;
frame interval 1/2/3/4 and (m, n) in {(1,1), (2,1), (2,2)} (each a stage-1 run of its own, since
the window sets the video model's frame count); and a plain image behaviour-cloning baseline with
VidMan's wall-clock (stage 1 + stage 2 seconds of the same seed). ``vidman`` (two-stage, action-only,
adapter, unfrozen, pure noise, s=3, (2,2)) is the reference row of every axis, trained once.
"""

from __future__ import annotations

import html
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from vidman.config import WindowConfig
from vidman.errors import InvalidInput, MissingInput
from vidman.evaluation.runs import eval_metaworld, eval_offline
from vidman.pipelines.profiles import ABLATE_PROFILES, Profile, ablate_profile  # noqa: F401  (re-exported)
from vidman.pipelines.quickstart import Phases, _eval_summary, _expand, _offline_summary, prepare_data, write_profile
from vidman.training.configs import BCTrainConfig, Stage1Config, Stage2Config
from vidman.training.stages import finetune, pretrain

# -- the variant table ---------------------------------------------------------------------------

@dataclass
class Variant:
    """One trained configuration; rows of several ablation axes may share it (``vidman``)."""

    name: str  # run folder under OUT/runs and the --variants name
    kind: str = "two_stage"  # "two_stage" (stage 1 -> stage 2), "stage2_only" (no video pretraining), "bc"
    window: tuple[int, int, int] = (2, 2, 3)  # (m, n, s); a non-default window gets its own stage-1 run
    finetune: dict = field(default_factory=dict)  # Stage2Config settings it changes: variant, future_input, freeze_backbone
    closed_loop: bool = True  # False: the policy cannot act without ground-truth future frames

    def __post_init__(self) -> None:
        if self.kind not in ("two_stage", "stage2_only", "bc"):
            raise InvalidInput(f"Variant {self.name!r}: kind must be two_stage|stage2_only|bc, got {self.kind!r}")
        if len(self.window) != 3 or min(self.window[0], self.window[2]) < 1 or self.window[1] < 0:
            raise InvalidInput(f"Variant {self.name!r}: window must be (m>=1, n>=0, s>=1), got {self.window}")


VARIANTS: dict[str, Variant] = {v.name: v for v in [
    Variant("vidman"),
    Variant("stage2_only", kind="stage2_only"),
    Variant("cotrain", finetune={"variant": "cotrain"}),
    Variant("no_adapter", finetune={"variant": "no_adapter"}),
    Variant("frozen", finetune={"freeze_backbone": True}),
    Variant("zeros", finetune={"future_input": "zeros"}),
    Variant("clean", finetune={"future_input": "clean"}, closed_loop=False),
    Variant("interval1", window=(2, 2, 1)),
    Variant("interval2", window=(2, 2, 2)),
    Variant("interval4", window=(2, 2, 4)),
    Variant("mn11", window=(1, 1, 3)),
    Variant("mn21", window=(2, 1, 3)),
    Variant("bc", kind="bc"),  # last: its budget is the same seed's vidman wall-clock
]}

# The words for the reference configuration.
ALIASES = {"two_stage": "vidman", "action_only": "vidman", "adapter": "vidman", "unfrozen": "vidman",
           "noise": "vidman", "interval3": "vidman", "mn22": "vidman"}

CALVIN = "CALVIN avg len"
BRIDGE = "Bridge MSE / xyz / angle"
# (axis title, paper metric, [(variant, row label, paper number)]), docs/METHOD.md section 2.
AXES: list[tuple[str, str, list[tuple[str, str, str]]]] = [
    ("Training stages", CALVIN, [("vidman", "two-stage (video pretraining + action stage)", "3.42"),
                                 ("stage2_only", "stage 2 only (no video pretraining)", "2.89")]),
    ("Stage-2 objective", CALVIN, [("vidman", "action-only", "3.42"), ("cotrain", "co-train (video + action loss)", "2.70")]),
    ("Adapter", CALVIN, [("vidman", "adapter, backbone unfrozen", "3.42"),
                         ("no_adapter", "no adapter (action tokens before the blocks)", "1.54"),
                         ("frozen", "adapter, frozen backbone", "2.98")]),
    ("Stage-2 future input", BRIDGE, [("vidman", "pure noise", "4.8 / 32.7 / 37.6"), ("zeros", "zeros", "12.1 / 2.3 / 6.5"),
                                      ("clean", "clean future latents (offline only)", "11.2 / 6.6 / 0.4")]),
    ("Frame interval s", CALVIN, [("interval1", "s = 1", "2.24"), ("interval2", "s = 2", "2.82"), ("vidman", "s = 3", "3.42"),
                                  ("interval4", "s = 4", "3.03")]),
    ("History / future frames (m, n)", CALVIN, [("mn11", "(1, 1)", "2.09"), ("mn21", "(2, 1)", "2.80"), ("vidman", "(2, 2)", "3.42")]),
    ("Baseline", "-", [("bc", "image behaviour cloning (CNN + MSE chunk), same wall-clock", "-"), ("vidman", "VidMan", "-")]),
]

NEEDS_FUTURE = "n/a (needs future frames)"


CKPT_EVERY = 250  # stage-2 and BC checkpoints: the points of the learning curves (``vidman curves``)
KEEP_CHECKPOINTS = 1000  # keep them all


def resolve_variants(names: list[str] | str | None) -> list[str]:
    """Variant names in table order (aliases resolved, duplicates dropped); ``bc`` pulls in ``vidman``."""
    if names is None:
        return list(VARIANTS)
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    valid = sorted(VARIANTS) + sorted(ALIASES)
    chosen = set()
    for n in names:
        key = n.strip().replace("-", "_")
        key = ALIASES.get(key, key)
        if key not in VARIANTS:
            raise InvalidInput(f"unknown ablation variant {n!r}; valid names: {', '.join(valid)}")
        chosen.add(key)
    if not chosen:
        raise InvalidInput(f"no ablation variant given; valid names: {', '.join(valid)}")
    if "bc" in chosen:
        chosen.add("vidman")  # the BC baseline's wall-clock budget is VidMan's
    return [n for n in VARIANTS if n in chosen]


def window_of(v: Variant, prof: Profile) -> WindowConfig:
    m, n, s = v.window
    return WindowConfig(history=m, future=n, interval=s, cameras=prof.cameras)


def stage1_dir(out: Path, v: Variant, seed: int) -> Path:
    m, n, s = v.window
    return Path(out) / "stage1" / f"m{m}n{n}s{s}" / f"seed{seed}"


def run_dir(out: Path, name: str, seed: int) -> Path:
    return Path(out) / "runs" / name / f"seed{seed}"


def stage1_config(v: Variant, prof: Profile, seed: int) -> Stage1Config | None:
    """The variant's stage 1; None = no stage 1."""
    if v.kind != "two_stage":
        return None
    return Stage1Config.resolve(prof.preset, steps=prof.stage1_steps, batch_size=prof.batch_size, seed=seed,
                                window=window_of(v, prof), ckpt_every=250, prediction_type=prof.stage1_prediction_type,
                                residual=prof.stage1_residual)


def stage2_config(v: Variant, prof: Profile, seed: int) -> Stage2Config | None:
    """The variant's stage 2; None = not a VidMan run. Stage 2 only trains for stage 1 + stage 2 steps,
    so both arms take the same optimizer steps; from a stage-1 run the window is stage 1's."""
    if v.kind == "bc":
        return None
    kw = dict(batch_size=prof.batch_size, seed=seed, wrist_cameras=prof.wrist_cameras, ckpt_every=CKPT_EVERY,
              keep_checkpoints=KEEP_CHECKPOINTS, **v.finetune)
    if v.kind == "stage2_only":
        m, n, s = v.window
        return Stage2Config.resolve(prof.preset, steps=prof.stage1_steps + prof.stage2_steps, history=m, future=n,
                                    interval=s, cameras=prof.cameras, **kw)
    return Stage2Config.resolve(prof.preset, steps=prof.stage2_steps, **kw)


# -- running -------------------------------------------------------------------------------------

def _train_seconds(run: Path) -> float:
    path = Path(run) / "train_result.json"
    if not path.exists():
        raise MissingInput(f"{path}: the run has no train_result.json; did its training finish?")
    return float(json.loads(path.read_text())["seconds"])


def _train_variant(v: Variant, prof: Profile, seed: int, out: Path, phases: Phases, console, video_data: list[str],
                   target: str) -> dict:
    """Train one variant (its stage 1 first when needed); returns {"run", "seconds"}."""
    from vidman.training.bc import train_bc

    run, vae = run_dir(out, v.name, seed), out / "vae"
    if v.kind == "bc":
        ref = phases.done.get(f"vidman/seed{seed}: train", {}).get("result")
        if not ref:
            raise RuntimeError(f"bc/seed{seed}: the vidman run of this seed must be trained first (its wall-clock is the budget)")
        m, n, s = v.window
        window = WindowConfig(history=m, future=n, interval=s, cameras=prof.cameras, wrist_cameras=prof.wrist_cameras)
        train_bc([target], run, BCTrainConfig.resolve(window=window, image_size=prof.size, seconds=ref["seconds"],
                                                      batch_size=prof.batch_size, seed=seed, ckpt_every=CKPT_EVERY,
                                                      keep_checkpoints=KEEP_CHECKPOINTS))
        return {"run": str(run), "seconds": _train_seconds(run)}
    seconds = 0.0
    s1 = None
    s1_cfg = stage1_config(v, prof, seed)
    if s1_cfg is not None:
        s1 = stage1_dir(out, v, seed)
        m, n, s = v.window
        phases.run(f"stage 1 m{m}n{n}s{s}/seed{seed}", lambda: str(pretrain(video_data, s1, s1_cfg, vae=str(vae))), console)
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
            run, ",".join(targets), prof.eval_episodes, seed, workers, prof.max_steps)), console)
    return {"seconds": trained["seconds"], "offline": offline, "closed_loop": closed}


def ablate(out: str = "vidman_ablate", budget: str = "ablate", variants: list[str] | None = None, seeds: int = 1,
           workers: int = 2, first_seed: int = 0) -> dict:
    """Run the ablation variants (None = all) for ``seeds`` seeds on one dataset; write OUT/results.{md,html,json}.

    Re-running resumes: finished phases are skipped and training resumes from its checkpoints."""
    from rich.console import Console

    names = resolve_variants(variants)
    if seeds < 1:
        raise InvalidInput(f"--seeds must be >= 1, got {seeds}")
    prof = ablate_profile(budget)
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
    command = (f"vidman ablate --out {out} --budget {budget} --seeds {seeds} --workers {workers}"
               + (f" --first-seed {first_seed}" if first_seed else "")
               + (f" --variants {','.join(variants)}" if variants else ""))
    results = {"budget": budget, "profile": asdict(prof), "tasks": targets, "pretrain_tasks": extra,
               "seeds": seed_list, "variants": summary, "runs": records,
               "command": command, "argv": sys.argv, "machine": machine_info(),
               "seconds": time.time() - t_start,
               # a resumed run's own wall time says little: the sum of every phase's recorded time does
               "phase_seconds": float(sum(v["seconds"] for v in phases.done.values())), "paper": [{"axis": a, "metric": m, "rows": rows} for a, m, rows in AXES]}
    write_results(out, results)
    console.print(render_markdown(results))
    return results


# -- results -------------------------------------------------------------------------------------

def mean_std(values: list[float | None]) -> tuple[float, float, int] | None:
    """(mean, population std, count) over the values that exist; None when there are none."""
    vals = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return None
    return float(np.mean(vals)), float(np.std(vals)), len(vals)


def summarize(records: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """Per variant: mean / std / count over seeds of success (per task and mean), offline metrics, seconds."""
    out = {}
    for name, by_seed in records.items():
        runs = list(by_seed.values())
        closed = [r["closed_loop"] for r in runs if r.get("closed_loop")]
        tasks = sorted({t for c in closed for t in c["tasks"]})
        out[name] = {
            "seeds": len(runs),
            "closed_loop": bool(closed),
            "success": mean_std([c["mean_success"] for c in closed]),
            "tasks": {t: mean_std([c["tasks"].get(t) for c in closed]) for t in tasks},
            **{k: mean_std([(r.get("offline") or {}).get(k) for r in runs])
               for k in ("mse", "xyz_accuracy", "angle_accuracy", "gripper_accuracy", "baseline_mean_action_mse")},
            "seconds": mean_std([r.get("seconds") for r in runs]),
        }
    return out


def fmt(stat: tuple[float, float, int] | None, digits: int = 2, scale: float = 1.0, missing: str = "-") -> str:
    """'0.40 ± 0.10' over several seeds, '0.40' for one, ``missing`` when absent."""
    if stat is None:
        return missing
    mean, std, n = stat
    return f"{mean * scale:.{digits}f}" + (f" ± {std * scale:.{digits}f}" if n > 1 else "")


def table_rows(results: dict) -> list[dict]:
    """Header + one dict per table row (group headers have "group"); shared by markdown and HTML."""
    summary, tasks = results["variants"], results["tasks"]
    header = ["variant", *[t.removesuffix("-v3") for t in tasks], "mean success", "offline MSE (min-max actions)", "xyz acc %",
              "angle acc %", "train min", "paper"]
    rows: list[dict] = [{"header": header}]
    for axis, metric, entries in AXES:
        present = [(n, label, paper) for n, label, paper in entries if n in summary]
        if not [n for n, _, _ in present if n != "vidman"]:
            continue  # this axis's variants were not run
        rows.append({"group": axis, "metric": metric})
        for name, label, paper in present:
            s = summary[name]
            no_cl = NEEDS_FUTURE if not VARIANTS[name].closed_loop else "-"
            cells = [label, *[fmt(s["tasks"].get(t), missing=no_cl) for t in tasks], fmt(s["success"], missing=no_cl),
                     fmt(s["mse"], 3), fmt(s["xyz_accuracy"], 1, 100), fmt(s["angle_accuracy"], 1, 100),
                     fmt(s["seconds"], 1, 1 / 60), paper]
            rows.append({"cells": cells, "variant": name})
    return rows


def _phase_minutes(results: dict) -> float:
    return results.get("phase_seconds", results["seconds"]) / 60


def render_markdown(results: dict) -> str:
    rows = table_rows(results)
    header = rows[0]["header"]
    lines = [f"# vidman ablate ({results['budget']})", "",
             f"Targets: {', '.join(results['tasks'])}; {results['profile']['demos_per_task']} demos per target task; "
             f"stage 1 also on {len(results['pretrain_tasks'])} other tasks' videos. Seeds: {results['seeds']} "
             "(mean ± std over seeds). Closed-loop success on held-out configurations "
             f"({results['profile']['eval_episodes']} episodes per task); offline metrics on held-out episodes. "
             "The paper column is the paper's number for the same row (docs/METHOD.md section 2).", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows[1:]:
        if "group" in r:
            lines.append(f"| **{r['group']}** (paper: {r['metric']}) |" + " |" * (len(header) - 1))
        else:
            lines.append("| " + " | ".join(r["cells"]) + " |")
    m = results["machine"]
    lines += ["", f"Machine: {m['platform']}, {m['cpu_count']} CPUs, torch {m['torch']}, python {m['python']}. "
              f"Compute: {_phase_minutes(results):.1f} min, the sum of every phase's time (data, VAE, training, "
              "evaluation; over all resumptions).", "", f"Command: `{results['command']}`", ""]
    return "\n".join(lines)


def render_html(results: dict) -> str:
    rows = table_rows(results)
    header = rows[0]["header"]
    e = html.escape
    body = ["<tr>" + "".join(f"<th>{e(h)}</th>" for h in header) + "</tr>"]
    for r in rows[1:]:
        if "group" in r:
            body.append(f'<tr class="group"><td colspan="{len(header)}">{e(r["group"])} '
                        f'<span class="metric">paper: {e(r["metric"])}</span></td></tr>')
        else:
            cls = ' class="ref"' if r["variant"] == "vidman" else ""
            body.append(f"<tr{cls}>" + "".join(f"<td>{e(c)}</td>" for c in r["cells"]) + "</tr>")
    m = results["machine"]
    css = ("body{font-family:system-ui,sans-serif;margin:2em;color:#222}table{border-collapse:collapse;font-size:14px}"
           "th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}td:first-child,th:first-child{text-align:left}"
           "th{background:#f0f0f0}tr.group td{background:#e8eef8;font-weight:bold;text-align:left}"
           ".metric{font-weight:normal;color:#555;margin-left:1em}tr.ref td{color:#335}code{background:#f4f4f4;padding:2px 4px}")
    return (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>vidman ablate</title><style>{css}</style></head>"
            f"<body><h1>vidman ablate ({e(results['budget'])})</h1>"
            f"<p>Targets: {e(', '.join(results['tasks']))}; {results['profile']['demos_per_task']} demos per task; "
            f"seeds {e(str(results['seeds']))} (mean ± std). Closed-loop success on held-out configurations; "
            f"offline metrics on held-out episodes; paper column from the VidMan paper.</p>"
            f"<table>{''.join(body)}</table>"
            f"<p>Machine: {e(m['platform'])}, {m['cpu_count']} CPUs, torch {e(m['torch'])}. "
            f"Compute: {_phase_minutes(results):.1f} min, the sum of every phase's time.</p>"
            f"<p>Command: <code>{e(results['command'])}</code></p>"
            "</body></html>")


def machine_info() -> dict:
    import torch

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "python": platform.python_version(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def write_results(out: Path, results: dict) -> None:
    from vidman.io import atomic_write_text, save_json

    out = Path(out)
    save_json(out / "results.json", results)
    for name, text in (("results.md", render_markdown(results)), ("results.html", render_html(results))):
        atomic_write_text(out / name, text)
