"""One self-contained HTML report of a run directory (layout: docs/DESIGN.md, "Run directory layout").

``build_report(run_dir)`` reads whatever the run has produced (run.json, metrics.jsonl, the stage-1
run named by ``init``, eval/eval.json + eval/videos/*.mp4, offline.json + offline_episode.npz,
video_pred/) and writes ``run_dir/report/index.html`` with the figures as PNGs beside it. The HTML
embeds every image and video as a base64 data URI and uses inline CSS only, so the single file
reads offline. A missing piece renders as "not available: <what produces it>"; a malformed file
raises ValueError naming it. Comparison runs (e.g. the no-pretraining ablation) add columns to the
tables and curves to the figures.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vidman.evaluation import plots
from vidman.evaluation.paper import (CALVIN_ABLATIONS, CALVIN_REFERENCE, METAWORLD_REFERENCE, OXE_OFFLINE_REFERENCE,
                                     SWEEPS)
from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_write_text

# what produces each artefact, for the "not available" notes
PRODUCERS = {
    "run.json": "the trainer (vidman.training) at the start of a run",
    "metrics.jsonl": "the trainer's step logging",
    "eval": "closed-loop evaluation (vidman.evaluation.closed_loop), writing eval/eval.json and eval/videos/",
    "offline.json": "offline action evaluation (vidman.evaluation.runs.eval_offline)",
    "offline_episode.npz": "offline evaluation with arrays (vidman.evaluation.offline.save_offline(..., gt, pred))",
    "video_pred": "video-prediction evaluation of a stage-1 model (vidman.evaluation.video), writing video_pred/",
}

CSS = """
:root { --fg:#1f2328; --muted:#59636e; --line:#d1d9e0; --bg:#f6f8fa; --accent:#0b5cad; --good:#1a7f37; }
* { box-sizing: border-box; }
body { font: 15px/1.5 -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: var(--fg);
       margin: 0; background: #fff; }
header { background: #0d1b2a; color: #fff; padding: 22px 40px 16px; }
header h1 { margin: 0 0 4px; font-size: 24px; }
header .meta { color: #c9d1d9; font-size: 13px; }
header .meta code { color: #fff; background: rgba(255,255,255,.12); }
nav { background: var(--bg); border-bottom: 1px solid var(--line); padding: 8px 40px; font-size: 14px;
      position: sticky; top: 0; z-index: 1; }
nav a { color: var(--accent); text-decoration: none; margin-right: 18px; }
main { max-width: 1180px; margin: 0 auto; padding: 8px 40px 40px; }
section { border-bottom: 1px solid var(--line); padding: 10px 0 22px; }
h2 { font-size: 20px; margin: 18px 0 10px; }
h3 { font-size: 16px; margin: 16px 0 8px; color: #24292f; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 14px; }
th, td { border: 1px solid var(--line); padding: 4px 10px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
thead th { background: var(--bg); }
tr.ours td { font-weight: 600; background: #eef6ff; }
.na { color: var(--muted); background: var(--bg); border-left: 3px solid var(--line); padding: 6px 12px;
      margin: 8px 0; font-size: 14px; }
.big { font-size: 32px; font-weight: 700; color: var(--good); margin-right: 8px; }
.row { display: flex; flex-wrap: wrap; gap: 24px; align-items: flex-start; }
figure { margin: 8px 0; }
figure img, figure video { max-width: 100%; border: 1px solid var(--line); border-radius: 4px; }
figcaption { font-size: 13px; color: var(--muted); }
.video { width: 340px; }
.video video { width: 100%; image-rendering: pixelated; }
.video img { width: 100%; image-rendering: pixelated; }
img.grid { image-rendering: pixelated; }
pre { background: var(--bg); border: 1px solid var(--line); padding: 12px; font-size: 12.5px;
      overflow: auto; max-height: 520px; border-radius: 4px; }
code { background: var(--bg); padding: 1px 4px; border-radius: 3px; font-size: 13px; }
details summary { cursor: pointer; color: var(--accent); margin: 6px 0; }
.muted { color: var(--muted); font-size: 13px; }
"""


# ----------------------------------------------------------------------------- reading the run


def _load_json(path: Path) -> Any | None:
    """Parsed JSON, or None if the file does not exist; a malformed file raises naming it."""
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InvalidInput(f"{path}: malformed JSON ({e})") from e


def _resolve_run(ref: str | None, run_dir: Path) -> Path | None:
    """A run directory named in run.json (absolute, relative to the run, or to its parent)."""
    if not ref:
        return None
    for cand in (Path(ref), run_dir / ref, run_dir.parent / ref):
        if cand.is_dir():
            return cand
    return None


def _decode_video(path: Path, max_frames: int = 400) -> np.ndarray:
    """uint8 (T, H, W, 3) frames of an mp4, decoded with PyAV."""
    import av

    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for _, f in zip(range(max_frames), container.decode(video=0))]
    if not frames:
        raise InvalidInput(f"{path}: no video frames")
    return np.stack(frames)


# ----------------------------------------------------------------------------- HTML pieces


def _e(x: Any) -> str:
    return html.escape(str(x))


def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _img(path: Path, caption: str = "", cls: str = "") -> str:
    cap = f"<figcaption>{_e(caption)}</figcaption>" if caption else ""
    klass = f' class="{cls}"' if cls else ""
    return f'<figure><img{klass} src="{_data_uri(path, "image/png")}" alt="{_e(caption or path.name)}">{cap}</figure>'


def _na(what: str, producer_key: str) -> str:
    return f'<div class="na">not available: {_e(what)} (produced by {_e(PRODUCERS[producer_key])})</div>'


def _fmt(v: Any, pct: bool = False, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "&ndash;"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if isinstance(v, float) and math.isinf(v):
            return "&infin;"
        return f"{100 * v:.1f}%" if pct else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))
    return _e(v)


def _table(header: list[str], rows: list[list[str]], ours: set[int] = frozenset()) -> str:
    """An HTML table; cells are already-escaped HTML, rows in ``ours`` are highlighted."""
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join(
        f'<tr{" class=ours" if i in ours else ""}>' + "".join(f"<td>{c}</td>" for c in r) + "</tr>"
        for i, r in enumerate(rows)
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# ----------------------------------------------------------------------------- sections


def _section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{anchor}"><h2>{_e(title)}</h2>{body}</section>'


def _learning_curves_section(curves_dir: Path) -> str:
    data = _load_json(curves_dir / "curves.json")
    if data is None or not (curves_dir / "curves.png").is_file():
        return f'<section id="learning"><h2>Learning curves</h2>{_na(f"curves in {curves_dir}", "curves.json")}</section>'
    rows = []
    for label, pts in data["curves"].items():
        for p in pts:
            sd = lambda k: "" if p.get(f"{k}_std") is None else f" ± {p[f'{k}_std']:.2f}"  # noqa: E731
            rows.append([label, str(p["step"]), f"{p['seconds'] / 60:.1f}",
                         "n/a" if p["success"] is None else f"{p['success']:.2f}{sd('success')}",
                         "n/a" if p["xyz_accuracy"] is None else f"{p['xyz_accuracy']:.2f}{sd('xyz_accuracy')}",
                         str(p["seeds"])])
    return ('<section id="learning"><h2>Learning curves</h2>'
            + _img(curves_dir / "curves.png", "success and offline xyz accuracy at each kept checkpoint, "
                   "against steps and training wall-clock")
            + _table(["run", "step", "wall-clock (min)", "success", "xyz accuracy", "seeds"], rows) + "</section>")


def _curves_section(runs: dict[str, Path], run_json: dict | None, out_dir: Path) -> str:
    sources: dict[str, Path] = {}
    notes = []
    init = _resolve_run((run_json or {}).get("init"), runs["this run"])
    if (run_json or {}).get("init") and init is None:
        notes.append(f'<div class="na">stage-1 run {_e(run_json["init"])} named by run.json "init" was not found</div>')
    if init is not None:
        if (init / "metrics.jsonl").is_file():
            sources[f"stage 1 ({init.name})"] = init / "metrics.jsonl"
        else:
            notes.append(_na(f"stage-1 metrics.jsonl in {init}", "metrics.jsonl"))
    for label, d in runs.items():
        if (d / "metrics.jsonl").is_file():
            sources[label] = d / "metrics.jsonl"
        else:
            notes.append(_na(f"metrics.jsonl of {label} ({d})", "metrics.jsonl"))
    body = "".join(notes)
    try:
        png = plots.plot_loss_curves(sources, out_dir / "loss_curves.png") if sources else None
    except ValueError as e:  # files exist but hold no loss values
        png, body = None, body + f'<div class="na">no loss curve: {_e(e)}</div>'
    if png is not None:
        body += _img(png, "training loss vs step (EMA-smoothed, raw values faint), log scale")
        last = []
        for label, p in sources.items():
            steps, vals = plots.read_metrics_jsonl(p)
            if len(vals):
                last.append([_e(label), str(int(steps[-1])), _fmt(float(vals[-1]), digits=4),
                             _fmt(float(np.min(vals)), digits=4)])
        body += _table(["run", "last step", "last loss", "min loss"], last)
    return _section("curves", "Training curves", body)


def _success_rates(ev: dict) -> dict[str, float]:
    return {t: r.get("success_rate", float("nan")) for t, r in ev["tasks"].items()}


def _eval_section(runs: dict[str, Path], out_dir: Path, max_videos: int, max_video_bytes: int) -> str:
    present = {lb: ev for lb, d in runs.items() if (ev := _load_json(d / "eval" / "eval.json")) is not None}
    for label, ev in present.items():
        if not isinstance(ev, dict) or not isinstance(ev.get("tasks"), dict):
            raise InvalidInput(f"{runs[label] / 'eval' / 'eval.json'}: missing the 'tasks' mapping")
    ours = present.get("this run")
    body = ""
    if ours is None:
        body += _na(str(runs["this run"] / "eval" / "eval.json"), "eval")
    else:
        body += (f'<p><span class="big">{_fmt(ours.get("mean_success"), pct=True)}</span>mean success over '
                 f'{len(ours["tasks"])} task(s)</p>')
        if ours.get("settings"):
            body += f'<p class="muted">settings: {_e(json.dumps(ours["settings"]))}</p>'
    if present:
        labels = list(present)
        tasks = sorted(set().union(*[ev["tasks"].keys() for ev in present.values()]))
        rows = []
        for t in tasks:
            cells = [_fmt(present[lb]["tasks"][t].get("success_rate"), pct=True) if t in present[lb]["tasks"] else "&ndash;"
                     for lb in labels]
            first = present[labels[0]]["tasks"].get(t) or {}
            rows.append([_e(t), *cells, _fmt(first.get("episodes")), _fmt(first.get("mean_length"), digits=1)])
        rows.append(["<b>mean</b>", *[f'<b>{_fmt(present[lb].get("mean_success"), pct=True)}</b>' for lb in labels], "", ""])
        header = ["task", *[_e(lb) for lb in labels], f"episodes ({_e(labels[0])})", "mean length"]
        body += "<h3>Success per task</h3>" + _table(header, rows)
        groups = {lb: ev["groups"] for lb, ev in present.items() if ev.get("groups")}
        if groups:
            names = list(next(iter(groups.values())))
            grows = [[_e(g), *[_fmt(groups[lb].get(g), pct=True) for lb in groups]] for g in names]
            body += "<h3>MT50 task groups</h3>" + _table(["group", *[_e(lb) for lb in groups]], grows)
        bars = plots.plot_success_bars(_success_rates(present[labels[0]]), out_dir / "success.png", label=labels[0],
                                       others={lb: _success_rates(present[lb]) for lb in labels[1:]})
        body += _img(bars, "success rate per task")
    body += _metaworld_reference(ours.get("mean_success") if ours else None, bool(ours and ours.get("groups")))
    if ours is not None:
        body += "<h3>Rollouts</h3>" + _videos(runs["this run"] / "eval", ours, out_dir, max_videos, max_video_bytes)
    return _section("eval", "Closed-loop evaluation", body)


def _metaworld_reference(mean: float | None, mt50: bool = False) -> str:
    rows = [[_e(k), _fmt(v, pct=True)] for k, v in METAWORLD_REFERENCE.items()]
    ours = set()
    if mean is not None and mt50:  # a mean over a few tasks beside MT50 averages would mislead
        rows.append(["this run", _fmt(mean, pct=True)])
        ours = {len(rows) - 1}
    return ("<h3>Published Meta-World MT50 results</h3>"
            '<p class="muted">image-based policies, all 50 tasks, 50 scripted demos per task (docs/METHOD.md section 7); '
            "comparable only when this run is evaluated on MT50 with held-out configurations.</p>"
            + _table(["method", "avg success"], rows, ours))


def _videos(eval_dir: Path, ev: dict, out_dir: Path, max_videos: int, max_video_bytes: int) -> str:
    """Up to ``max_videos`` rollouts (successes and failures alternating) as <video> + filmstrip."""
    eps = [e for e in ev.get("episodes", []) if e.get("video")]
    succ, fail = [e for e in eps if e.get("success")], [e for e in eps if not e.get("success")]
    chosen = [e for pair in zip(succ, fail) for e in pair] + succ[len(fail):] + fail[len(succ):]
    items = [(eval_dir / e["video"], e) for e in chosen]
    if not items:
        items = [(p, {}) for p in sorted((eval_dir / "videos").glob("*.mp4"))]
    items = [(p, e) for p, e in items if p.is_file()][:max_videos]
    if not items:
        return _na(f"rollout videos in {eval_dir / 'videos'}", "eval")
    cards = []
    for i, (path, e) in enumerate(items):
        status = "" if not e else (" &middot; success" if e.get("success") else " &middot; failure")
        length = f" &middot; {e['length']} steps" if e.get("length") is not None else ""
        cap = f"<figcaption>{_e(path.name)}{status}{length}</figcaption>"
        video = ""
        if path.stat().st_size <= max_video_bytes:
            video = f'<video controls loop muted src="{_data_uri(path, "video/mp4")}"></video>'
        else:
            video = f'<div class="na">video {_e(path.name)} not embedded ({path.stat().st_size} bytes)</div>'
        try:
            frames = _decode_video(path)
            strip = plots.filmstrip(frames, out_dir / f"filmstrip_{i}.png", every=max(1, len(frames) // 6), max_frames=6)
            still = f'<img src="{_data_uri(strip, "image/png")}" alt="filmstrip of {_e(path.name)}">'
        except Exception as err:  # noqa: BLE001 - an undecodable video is reported, not fatal
            still = f'<div class="na">could not decode {_e(path.name)}: {_e(err)}</div>'
        cards.append(f'<figure class="video">{video}{still}{cap}</figure>')
    return f'<div class="row">{"".join(cards)}</div>'


OFFLINE_ROWS = [  # (key, label, is a fraction)
    ("xyz_angle_avg", "avg of xyz and angle accuracy", True), ("xyz_accuracy", "xyz accuracy", True),
    ("angle_accuracy", "angle (direction) accuracy", True), ("rotation_accuracy", "rotation (Euler) angle accuracy", True),
    ("gripper_accuracy", "gripper accuracy", True), ("mse", "MSE (actions min-max normalised to [-1, 1] over the training episodes, summed over dims)", False),
    ("num_steps", "steps", False), ("num_moving", "moving steps", False),
]


def _offline_section(runs: dict[str, Path], out_dir: Path) -> str:
    present = {lb: m for lb, d in runs.items() if (m := _load_json(d / "offline.json")) is not None}
    body = ""
    if "this run" not in present:
        body += _na(str(runs["this run"] / "offline.json"), "offline.json")
    if present:
        rows = [[_e(name)] + [_fmt(m.get(key), pct=frac) for m in present.values()] for key, name, frac in OFFLINE_ROWS]
        body += _table(["metric"] + [_e(lb) for lb in present], rows)
        body += ('<p class="muted">Octo\'s definitions: accuracies over moving steps (|a<sub>xyz</sub>| &gt; 0.01), '
                 "angle &lt; 0.5 rad; xyz also needs each length &gt; half the other; rotation accuracy uses the "
                 "same test on dims 3..5 over rotating steps (&ndash; when actions have none, e.g. Meta-World).</p>")
    ref_rows = [[_e(k), f"{v[0]:.1f}%", f"{v[1]:.1f}", f"{v[2]:.1f}%"] for k, v in OXE_OFFLINE_REFERENCE.items()]
    body += ("<h3>Paper reference (Open X-Embodiment, offline)</h3>"
             + _table(["dataset", "VidMan avg xyz/angle acc", "VidMan MSE", "Octo-base avg acc"], ref_rows)
             + '<p class="muted">Stage-2 input on Bridge (MSE / xyz / angle): pure noise 4.8 / 32.7 / 37.6, '
             "zeros 12.1 / 2.3 / 6.5, clean future latents 11.2 / 6.6 / 0.4.</p>")
    npz_path = runs["this run"] / "offline_episode.npz"
    if npz_path.is_file():
        with np.load(npz_path, allow_pickle=False) as z:
            for k in ("gt", "pred"):
                if k not in z:
                    raise InvalidInput(f"{npz_path}: missing array {k!r} (has {sorted(z.files)})")
            names = [str(n) for n in z["dim_names"]] if "dim_names" in z else None
            png = plots.plot_action_dims(z["gt"], z["pred"], names, out_dir / "action_dims.png")
        body += "<h3>Predicted vs true actions</h3>" + _img(png, "first action of each predicted chunk vs ground truth, per dimension")
    else:
        body += _na(f"per-dimension action plot ({npz_path.name})", "offline_episode.npz")
    return _section("offline", "Offline action metrics", body)


def _video_pred_run(run_dir: Path, run_json: dict | None) -> Path:
    """Video prediction belongs to the stage-1 model: a stage-2 run shows its init run's."""
    if (run_dir / "video_pred").is_dir():
        return run_dir
    init = _resolve_run((run_json or {}).get("init"), run_dir)
    return init if init is not None and (init / "video_pred").is_dir() else run_dir


def _video_pred_section(run_dir: Path) -> str:
    vp = run_dir / "video_pred"
    metrics = _load_json(vp / "metrics.json")
    grids = sorted(vp.glob("*.png")) if vp.is_dir() else []
    if metrics is None and not grids:
        return _section("video", "Video prediction", _na(str(vp), "video_pred"))
    body = ""
    if metrics is not None:
        model, base = metrics.get("model"), metrics.get("copy_last_frame")
        if not isinstance(model, dict):
            raise InvalidInput(f"{vp / 'metrics.json'}: missing the 'model' metrics object")
        rows = [["model", _fmt(model.get("psnr_mean"), digits=2), _fmt(model.get("ssim_mean"))]]
        extra = [("anchored", "model, history-anchored (real last frame + decoded change)"),
                 ("copy_last_frame", "copy last frame (baseline)"),
                 ("copy_last_frame_decoded", "copy last frame through the VAE"),
                 ("vae_reconstruction", "VAE reconstruction of the true future (ceiling)")]
        for key, label in extra:
            if isinstance(metrics.get(key), dict):
                rows.append([label, _fmt(metrics[key].get("psnr_mean"), digits=2), _fmt(metrics[key].get("ssim_mean"))])
        body += _table(["prediction", "PSNR (dB)", "SSIM"], rows, {0})
        lat = metrics.get("latent_mse")
        if isinstance(lat, dict):
            body += (f'<p>Future-latent MSE: model {_fmt(lat.get("model_mean"), digits=4)}, '
                     f'copy last frame {_fmt(lat.get("copy_last_frame_mean"), digits=4)} (lower is better).</p>')
        per = []
        for i, (ps, ss) in enumerate(zip(model.get("psnr", []), model.get("ssim", []))):
            ref = [_fmt(base["psnr"][i], digits=2), _fmt(base["ssim"][i])] if base else ["&ndash;", "&ndash;"]
            per.append([f"+{i + 1}", _fmt(ps, digits=2), _fmt(ss)] + ref)
        if per:
            body += "<h3>Per future frame</h3>" + _table(["frame", "model PSNR", "model SSIM", "copy PSNR", "copy SSIM"], per)
        body += '<p class="muted">A world model that does not beat the copy-last-frame baseline has learned no dynamics.</p>'
    else:
        body += _na(str(vp / "metrics.json"), "video_pred")
    body += "".join(_img(g, g.name, "grid") for g in grids) if grids else _na(f"prediction grids in {vp}", "video_pred")
    return _section("video", "Video prediction", body)


def _paper_section() -> str:
    rows = [[_e(k), *[f"{x:.1f}" for x in v[0]], f"{v[1]:.2f}"] for k, v in CALVIN_REFERENCE.items()]
    abl = []
    for ablation, settings in CALVIN_ABLATIONS.items():
        if ablation in SWEEPS:  # one row: "1 / 2 / 3 / 4" | "2.24 / 2.82 / 3.42 / 3.03"
            abl.append([_e(ablation), _e(" / ".join(settings)), _e(" / ".join(f"{v:.2f}" for v in settings.values()))])
        else:
            abl += [[_e(ablation), _e(setting), _fmt(v, digits=2)] for setting, v in settings.items()]
    body = ("<details><summary>CALVIN ABC&rarr;D results and ablations from the paper</summary>"
            + _table(["method", "1", "2", "3", "4", "5", "avg len"], rows, {2})
            + '<p class="muted">Later public results: VPP 4.33, Seer-Large 4.30, FLOWER 4.54.</p>'
            + _table(["ablation", "variant", "avg len"], abl) + "</details>")
    return _section("paper", "Paper reference numbers", body)


def _config_section(run_json: dict | None, run_dir: Path) -> str:
    if run_json is None:
        return _section("config", "Configuration", _na(str(run_dir / "run.json"), "run.json"))
    def show(k: str) -> str:
        v = run_json.get(k)
        return _e(", ".join(map(str, v))) if isinstance(v, list) else (_e(v) if v is not None else "&ndash;")

    meta = [[k, show(k)] for k in ("stage", "code_version", "created", "init", "data")]
    body = _table(["field", "value"], meta)
    body += "<h3>Full config</h3><pre>" + _e(json.dumps(run_json.get("config", {}), indent=2, sort_keys=True)) + "</pre>"
    return _section("config", "Configuration", body)


# ----------------------------------------------------------------------------- the page


def build_report(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    compare: Mapping[str, str | Path] | None = None,
    max_videos: int = 4,
    max_video_bytes: int = 8_000_000,
    curves: str | Path | None = None,
) -> Path:
    """Write the run's report (default ``run_dir/report/index.html``) and return the HTML path.

    compare: {label: run_dir} of other runs whose success, offline metrics and loss curves are
    shown beside this run's. max_videos / max_video_bytes bound the embedded rollout videos.
    curves: a ``vidman curves`` output directory (curves.json + curves.png) to show as learning curves.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MissingInput(f"run directory not found: {run_dir}")
    runs = {"this run": run_dir}
    for label, d in (compare or {}).items():
        if label == "this run":
            raise InvalidInput("compare label 'this run' is reserved for the reported run")
        if not Path(d).is_dir():
            raise MissingInput(f"comparison run {label!r} directory not found: {d}")
        runs[label] = Path(d)
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    run_json = _load_json(run_dir / "run.json")
    stage = (run_json or {}).get("stage", "unknown stage")
    code = (run_json or {}).get("code_version", "unknown")
    sections = [
        _curves_section(runs, run_json, out),
        *([_learning_curves_section(Path(curves))] if curves else []),
        _eval_section(runs, out, max_videos, max_video_bytes),
        _offline_section(runs, out),
        _video_pred_section(_video_pred_run(run_dir, run_json)),
        _paper_section(),
        _config_section(run_json, run_dir),
    ]
    compared = f" &middot; compared with {_e(', '.join(list(runs)[1:]))}" if len(runs) > 1 else ""
    nav = "".join(f'<a href="#{a}">{t}</a>' for a, t in [("curves", "Training"), *([("learning", "Learning curves")] if curves else []), ("eval", "Closed loop"),
                  ("offline", "Offline actions"), ("video", "Video prediction"), ("paper", "Paper"), ("config", "Config")])
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>vidman report: {_e(run_dir.name)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1"><style>{CSS}</style></head>
<body><header><h1>vidman report: {_e(run_dir.name)}</h1>
<div class="meta">{_e(stage)} &middot; code <code>{_e(code)}</code> &middot; {_e(run_dir.resolve())}{compared}</div></header>
<nav>{nav}</nav><main>{"".join(sections)}</main></body></html>
"""
    index = out / "index.html"
    atomic_write_text(index, page)
    return index


__all__ = ["build_report", "METAWORLD_REFERENCE", "OXE_OFFLINE_REFERENCE", "CALVIN_REFERENCE"]
