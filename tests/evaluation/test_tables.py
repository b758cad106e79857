"""The result tables of ``vidman ablate`` (evaluation/tables.py): seeds summarised, Markdown and HTML."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest
import torch

import vidman.evaluation.tables as tables
from vidman.pipelines import ablate as ab
from vidman.pipelines.ablate import machine_info
from vidman.pipelines.ablation_axes import paper_axes
from vidman.pipelines.profiles import ablate_profile


def _record(success, tasks, mse, seconds, closed=True):
    return {"seconds": seconds, "offline": {"mse": mse, "xyz_accuracy": 0.5, "angle_accuracy": 0.25,
                                            "gripper_accuracy": 0.9, "baseline_mean_action_mse": 2.0},
            "closed_loop": {"mean_success": success, "tasks": tasks} if closed else None}


def _fake_results():
    records = {
        "vidman": {0: _record(0.4, {"push-v3": 0.6, "pick-place-v3": 0.2}, 1.0, 600),
                   1: _record(0.6, {"push-v3": 0.8, "pick-place-v3": 0.4}, 3.0, 720)},
        "clean": {0: _record(None, {}, 0.5, 300, closed=False), 1: _record(None, {}, 0.7, 300, closed=False)},
        "bc": {0: _record(0.1, {"push-v3": 0.2, "pick-place-v3": 0.0}, 2.0, 600)},
    }
    return {"budget": "ablate", "profile": asdict(ablate_profile("ablate")), "tasks": ["push-v3", "pick-place-v3"], "pretrain_tasks": ["a"],
            "seeds": [0, 1], "variants": tables.summarize(records), "runs": records, "command": "vidman ablate --seeds 2",
            "argv": [], "machine": machine_info(), "seconds": 1234.0,
            "paper": paper_axes()}


def test_summarize_mean_and_std_over_seeds():
    s = _fake_results()["variants"]
    assert s["vidman"]["success"] == pytest.approx((0.5, 0.1, 2))
    assert s["vidman"]["tasks"]["push-v3"] == pytest.approx((0.7, 0.1, 2))
    assert s["vidman"]["mse"] == pytest.approx((2.0, 1.0, 2))
    assert s["clean"]["success"] is None and not s["clean"]["closed_loop"]
    assert s["bc"]["seconds"] == (600.0, 0.0, 1)
    assert tables.fmt(None) == "-" and tables.fmt((0.5, 0.1, 2)) == "0.50 ± 0.10" and tables.fmt((0.5, 0.1, 1)) == "0.50"
    assert tables.fmt((0.255, 0.0, 1), 1, 100) == "25.5"


def test_markdown_and_html_tables(tmp_path):
    res = _fake_results()
    tables.write_results(tmp_path, res)
    md = (tmp_path / "results.md").read_text()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in md.splitlines() if line.startswith("| ")}
    assert "| variant | push | pick-place | mean success |" in md
    # vidman: per-task and mean success as mean ± std, offline MSE, xyz/angle in %, wall-clock minutes, paper number
    assert rows["pure noise"].split(" | ")[1:] == ["0.70 ± 0.10", "0.30 ± 0.10", "0.50 ± 0.10", "2.000 ± 1.000", "50.0 ± 0.0",
                                                   "25.0 ± 0.0", "11.0 ± 1.0", "4.8 / 32.7 / 37.6 |"]
    clean = rows["clean future latents (offline only)"]
    assert clean.count(tables.NEEDS_FUTURE) == 3 and "0.600 ± 0.100" in clean and "11.2 / 6.6 / 0.4" in clean
    assert "image behaviour cloning" in md and "0.10 |" in rows["image behaviour cloning (CNN + MSE chunk), same wall-clock"]
    assert "**Stage-2 future input** (paper: Bridge MSE / xyz / angle)" in md and "**Baseline**" in md
    assert "**Adapter**" not in md  # no variant of that axis ran
    assert "vidman ablate --seeds 2" in md and f"{res['machine']['cpu_count']} CPUs" in md
    page = (tmp_path / "results.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "<style>" in page and "http" not in page  # self-contained
    assert page.count('<tr class="group">') == 2 and "0.50 ± 0.10" in page and tables.NEEDS_FUTURE in page
    back = json.loads((tmp_path / "results.json").read_text())
    assert back["variants"]["vidman"]["success"] == pytest.approx([0.5, 0.1, 2]) and back["machine"]["torch"] == torch.__version__


def test_tables_render_from_the_results_record_alone(tmp_path):
    """The axes and paper numbers come from ``results["paper"]`` (what results.json records), and a variant
    without closed-loop results shows why: a results.json read back renders the same page."""
    res = _fake_results()
    tables.write_results(tmp_path, res)
    back = json.loads((tmp_path / "results.json").read_text())
    assert tables.render_markdown(back) == tables.render_markdown(res)
    assert tables.render_html(back) == tables.render_html(res)
    res["paper"] = [a for a in res["paper"] if a["axis"] == "Baseline"]
    md = tables.render_markdown(res)
    assert "**Baseline**" in md and "**Stage-2 future input**" not in md and tables.NEEDS_FUTURE not in md


def test_tables_name_the_image_augmentation_when_there_is_one():
    res = _fake_results()
    assert "shifted views" not in tables.render_markdown(res) and "shifted views" not in tables.render_html(res)
    res["profile"].update(shift_views=8, shift_pad=4)
    note = "8 shifted views of every frame, at most 4 px each way, for VidMan's stage 2 and the BC baseline alike"
    assert note in tables.render_markdown(res) and note.replace("'", "&#x27;") in tables.render_html(res)
    res["augmented"] = ab.AUGMENTED  # what ablate records since its stage 1 takes the views too
    note = "at most 4 px each way, for both VidMan stages (stage 2 from scratch too) and the BC baseline alike"
    assert note in tables.render_markdown(res) and note in tables.render_html(res)
