"""The HTML report from a fake run dir, the plots it uses, and a headless-Chromium render."""

import json
import re
import shutil
import subprocess

import av
import matplotlib.pyplot as plt
import numpy as np
import pytest

from vidman.evaluation import plots
from vidman.evaluation.offline import offline_metrics, save_offline
from vidman.evaluation.report import build_report


def _write_mp4(path, frames, fps=10):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.codec_context.width, s.codec_context.height, s.codec_context.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        for f in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def _frames(t=12, size=32, seed=0):
    """A moving bright square on a gradient: uint8 (T, H, W, 3)."""
    rng = np.random.default_rng(seed)
    base = np.linspace(40, 200, size, dtype=np.uint8)[None, :, None].repeat(size, 0).repeat(3, 2)
    out = np.repeat(base[None], t, 0).copy()
    for i in range(t):
        x = (2 * i) % (size - 8)
        out[i, 8:16, x : x + 8] = [250, 60, 30]
    out[..., 1] = np.clip(out[..., 1].astype(int) + rng.integers(0, 5, out[..., 1].shape), 0, 255)
    return out


def _write_metrics(path, n=60, scale=1.0):
    with open(path, "w") as f:
        for s in range(n):
            f.write(json.dumps({"step": s * 10, "loss": scale * (1.0 / (1 + s) + 0.05), "lr": 1e-4, "time": s}) + "\n")
        f.write('{"step": 600, "loss": 0.0')  # a half-written last line (run in progress) is tolerated


def _fake_run(root, with_compare=True):
    stage1 = root / "stage1"
    stage1.mkdir(parents=True)
    _write_metrics(stage1 / "metrics.jsonl", scale=2.0)
    run = root / "stage2"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({
        "stage": "stage2", "config": {"window": {"history": 2, "future": 2}, "lr": 1e-4, "hub": "http://example.com/x"},
        "data": ["/data/mw"], "init": "../stage1", "code_version": "abc1234", "created": "2025-01-01T00:00:00",
    }))
    _write_metrics(run / "metrics.jsonl")
    episodes = [
        {"task": "pick-place-v3", "config_seed": 1000, "config_index": i, "success": i == 0, "length": 12 if i == 0 else 500,
         "seed": i, "video": f"videos/pick-place-v3_{i:03d}.mp4"} for i in range(2)
    ]
    for i, ep in enumerate(episodes):
        _write_mp4(run / "eval" / ep["video"], _frames(seed=i))
    (run / "eval" / "eval.json").write_text(json.dumps({
        "tasks": {"pick-place-v3": {"success_rate": 0.5, "episodes": 2, "mean_length": 256.0},
                  "drawer-open-v3": {"success_rate": 1.0, "episodes": 2, "mean_length": 40.0}},
        "mean_success": 0.75, "groups": {"easy": 1.0, "medium": 0.5, "hard": 0.0},
        "episodes": episodes, "settings": {"episodes_per_task": 2, "max_steps": 500, "seed": 0},
    }))
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(30, 4))
    pred = gt + 0.1 * rng.normal(size=gt.shape)
    save_offline(run / "offline.json", offline_metrics(gt, pred, gt, pred, gripper_threshold=0.0), gt, pred,
                 ["dx", "dy", "dz", "gripper"])
    (run / "video_pred").mkdir()
    plt.imsave(run / "video_pred" / "grid_000.png", _frames(4)[:, :, :, :].reshape(4 * 32, 32, 3))
    (run / "video_pred" / "metrics.json").write_text(json.dumps({
        "model": {"psnr": [24.0, 21.5], "ssim": [0.81, 0.72], "psnr_mean": 22.75, "ssim_mean": 0.765, "num_samples": 8},
        "copy_last_frame": {"psnr": [22.0, 19.0], "ssim": [0.78, 0.66], "psnr_mean": 20.5, "ssim_mean": 0.72, "num_samples": 8},
    }))
    compare = {}
    if with_compare:
        other = root / "no_pretrain"
        (other / "eval").mkdir(parents=True)
        _write_metrics(other / "metrics.jsonl", scale=1.5)
        (other / "eval" / "eval.json").write_text(json.dumps({
            "tasks": {"pick-place-v3": {"success_rate": 0.2, "episodes": 2, "mean_length": 400.0}}, "mean_success": 0.2}))
        compare = {"no pretraining": other}
    return run, compare


def _attr_values(page):
    return re.findall(r'(?:src|href)\s*=\s*"([^"]*)"', page)


def test_report_has_every_section_and_no_external_urls(tmp_path):
    run, compare = _fake_run(tmp_path)
    index = build_report(run, compare=compare)
    assert index == run / "report" / "index.html"
    page = index.read_text()
    for heading in ["Training curves", "Closed-loop evaluation", "Success per task", "MT50 task groups",
                    "Published Meta-World MT50 results", "Rollouts", "Offline action metrics",
                    "Predicted vs true actions", "Video prediction", "copy last frame (baseline)",
                    "Paper reference numbers", "Configuration", "Full config", "abc1234"]:
        assert heading in page, heading
    assert "stage 1 (stage1)" in page and "no pretraining" in page and "75.0%" in page and "20.0%" in page
    assert "VPP" in page and "55.4%" in page and "3.42" in page  # paper reference numbers
    assert page.count("<video") == 2 and page.count('src="data:video/mp4;base64,') == 2
    assert "not available" not in page
    values = _attr_values(page)
    assert values and all(v.startswith("data:") or v.startswith("#") for v in values), values[:5]
    assert not re.search(r'(src|href)\s*=\s*["\']?\s*(https?:)?//', page)
    assert "<script" not in page and "<link" not in page
    for png in ["loss_curves.png", "success.png", "action_dims.png", "filmstrip_0.png", "filmstrip_1.png"]:
        assert (run / "report" / png).is_file(), png


def test_report_of_an_empty_run_renders_notes(tmp_path):
    run = tmp_path / "bare"
    run.mkdir()
    page = build_report(run, out_dir=tmp_path / "out").read_text()
    assert page.count("not available") >= 5
    assert "eval/eval.json" in page and "offline.json" in page and "video_pred" in page and "run.json" in page
    assert "Published Meta-World MT50 results" in page  # reference still shown


def test_report_malformed_file_names_it(tmp_path):
    run, _ = _fake_run(tmp_path, with_compare=False)
    (run / "eval" / "eval.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"eval\.json: malformed JSON"):
        build_report(run)
    (run / "eval" / "eval.json").write_text("{}")
    with pytest.raises(ValueError, match="'tasks' mapping"):
        build_report(run)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('\n{"step": 1}\nbroken line\n{"step": 2, "loss": 1.0}\n')
    with pytest.raises(ValueError, match=r"metrics\.jsonl:\d+: not a JSON object"):
        plots.read_metrics_jsonl(run / "metrics.jsonl")
    with pytest.raises(FileNotFoundError, match="comparison run 'x'"):
        build_report(run, compare={"x": tmp_path / "nope"})


def test_plots_write_readable_pngs(tmp_path):
    m = tmp_path / "m.jsonl"
    _write_metrics(m)
    steps, vals = plots.read_metrics_jsonl(m)
    assert len(steps) == 60 and steps[-1] == 590  # truncated last line skipped
    assert plots.smooth(np.ones(5)).tolist() == pytest.approx([1.0] * 5)  # debiased EMA of a constant
    outs = [
        plots.plot_loss_curves({"a": m}, tmp_path / "loss.png"),
        plots.plot_action_dims(np.zeros((10, 5)), np.ones((10, 5)), list("abcde"), tmp_path / "dims.png"),
        plots.plot_success_bars({"t1": 0.5, "t2": 1.0}, tmp_path / "bars.png", others={"b": {"t1": 0.1}}),
        plots.filmstrip(_frames(12), tmp_path / "strip.png", every=3),
    ]
    for p in outs:
        img = plt.imread(p)
        assert img.ndim == 3 and img.std() > 0.01, p
    assert plt.imread(outs[3]).shape[:2] == (32, 4 * 32 + 3 * 2)  # 4 frames and 3 gaps
    with pytest.raises(ValueError, match="2 dim_names for 5-d"):
        plots.plot_action_dims(np.zeros((10, 5)), np.ones((10, 5)), ["a", "b"], tmp_path / "x.png")
    with pytest.raises(ValueError, match="uint8"):
        plots.filmstrip(np.zeros((2, 4, 4, 3), np.float32), tmp_path / "x.png")


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="no chromium/chromium-browser binary (Debian: apt-get install chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    run, compare = _fake_run(tmp_path)
    index = build_report(run, compare=compare)
    shot = tmp_path / "shot.png"
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,2000",
           f"file://{index}"]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    assert shot.is_file()
    img = plt.imread(shot)
    assert img.shape[1] == 1280 and img[..., :3].std() > 0.05  # not a blank page


def test_learning_curves_without_closed_loop_draw_only_the_offline_row(tmp_path):
    import pytest
    from PIL import Image

    from vidman.evaluation.plots import plot_learning_curves

    pts = [{"step": s, "seconds": 10.0 * s, "success": None, "success_std": None, "xyz_accuracy": 0.1 * s,
            "xyz_accuracy_std": 0.01, "seeds": 2} for s in (1, 2, 3)]
    offline = Image.open(plot_learning_curves({"a": pts}, tmp_path / "offline.png")).size
    both = Image.open(plot_learning_curves({"a": [{**p, "success": 0.5, "success_std": 0.1} for p in pts]},
                                           tmp_path / "both.png")).size
    assert offline[0] == both[0] and offline[1] < 0.7 * both[1]  # one row of panels, not an empty success row
    with pytest.raises(ValueError, match="no point has a success or an xyz_accuracy"):
        plot_learning_curves({"a": [{**p, "xyz_accuracy": None} for p in pts]}, tmp_path / "none.png")
