"""The result tables of ``vidman ablate``: seeds summarised, then rendered as Markdown and as one
self-contained HTML page (``OUT/results.{json,md,html}``). Everything here reads the results record
alone (``results["paper"]`` names the axes and the paper's numbers), so a results.json renders again
without the variant table.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

import numpy as np

from vidman.io import atomic_write_text, save_json

NEEDS_FUTURE = "n/a (needs future frames)"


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
    """Header + one dict per table row (group headers have "group"); shared by markdown and HTML.
    The axes, their rows and the paper's numbers are the ones the results record (``results["paper"]``)."""
    summary, tasks = results["variants"], results["tasks"]
    header = ["variant", *[t.removesuffix("-v3") for t in tasks], "mean success", "offline MSE (min-max actions)", "xyz acc %",
              "angle acc %", "train min", "paper"]
    rows: list[dict] = [{"header": header}]
    for axis in results["paper"]:
        axis, metric, entries = axis["axis"], axis["metric"], axis["rows"]
        present = [(n, label, paper) for n, label, paper in entries if n in summary]
        if not [n for n, _, _ in present if n != "vidman"]:
            continue  # this axis's variants were not run
        rows.append({"group": axis, "metric": metric})
        for name, label, paper in present:
            s = summary[name]
            no_cl = NEEDS_FUTURE if not s["closed_loop"] else "-"  # a variant that cannot act without future frames
            cells = [label, *[fmt(s["tasks"].get(t), missing=no_cl) for t in tasks], fmt(s["success"], missing=no_cl),
                     fmt(s["mse"], 3), fmt(s["xyz_accuracy"], 1, 100), fmt(s["angle_accuracy"], 1, 100),
                     fmt(s["seconds"], 1, 1 / 60), paper]
            rows.append({"cells": cells, "variant": name})
    return rows


def _phase_minutes(results: dict) -> float:
    return results.get("phase_seconds", results["seconds"]) / 60


def _augment_note(results: dict) -> str:
    """The sentence naming a table's image augmentation (``--shift-views``), empty without it."""
    prof = results["profile"]
    if not prof.get("shift_views"):
        return ""
    # results of ablate before 5a6fd6f name no stages: their stage 1 had no views
    stages = results.get("augmented", ["VidMan's stage 2", "the BC baseline"])
    return (f" Image augmentation: {prof['shift_views']} shifted views of every frame, at most {prof['shift_pad']} px "
            f"each way, for {', '.join(stages[:-1])} and {stages[-1]} alike.")


def render_markdown(results: dict) -> str:
    rows = table_rows(results)
    header = rows[0]["header"]
    lines = [f"# vidman ablate ({results['budget']})", "",
             f"Targets: {', '.join(results['tasks'])}; {results['profile']['demos_per_task']} demos per target task; "
             f"stage 1 also on {len(results['pretrain_tasks'])} other tasks' videos. Seeds: {results['seeds']} "
             "(mean ± std over seeds). Closed-loop success on held-out configurations "
             f"({results['profile']['eval_episodes']} episodes per task); offline metrics on held-out episodes. "
             "The paper column is the paper's number for the same row (docs/METHOD.md section 2)."
             + _augment_note(results), "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows[1:]:
        if "group" in r:
            lines.append(f"| **{r['group']}** (paper: {r['metric']}) |" + " |" * (len(header) - 1))
        else:
            lines.append("| " + " | ".join(r["cells"]) + " |")
    m = results["machine"]
    lines += ["", f"Machine: {m['platform']}, {m['cpu_count']} CPUs, torch {m['torch']}, python {m['python']}. "
              f"Compute: {_phase_minutes(results):.1f} min, the sum of every phase's time (data, VAE, training, "
              "evaluation; over all resumptions).", "", f"Command: `{results['command']}`"
              + (f" (vidman {', '.join(results['commits'])})" if results.get("commits") else ""), ""]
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
            f"offline metrics on held-out episodes; paper column from the VidMan paper.{e(_augment_note(results))}</p>"
            f"<table>{''.join(body)}</table>"
            f"<p>Machine: {e(m['platform'])}, {m['cpu_count']} CPUs, torch {e(m['torch'])}. "
            f"Compute: {_phase_minutes(results):.1f} min, the sum of every phase's time.</p>"
            f"<p>Command: <code>{e(results['command'])}</code></p>"
            "</body></html>")


def write_results(out: Path, results: dict) -> None:
    out = Path(out)
    save_json(out / "results.json", results)
    for name, text in (("results.md", render_markdown(results)), ("results.html", render_html(results))):
        atomic_write_text(out / name, text)
