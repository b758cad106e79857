"""The paper's numbers (evaluation/paper.py, their one copy in the code) are docs/METHOD.md's."""

from __future__ import annotations

import re
from pathlib import Path

from vidman.evaluation import paper

METHOD = " ".join((Path(__file__).resolve().parents[2] / "docs" / "METHOD.md").read_text().split())  # unwrapped


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"\d+\.\d+", text)]


def test_ablation_numbers_are_the_method_pages_in_its_order():
    """Every number of the method page's ablation paragraph, in order, is the copy's: an edit of either
    (a changed, dropped, added or reordered number) fails here."""
    start = METHOD.index("Ablations on CALVIN (avg len):")
    paragraph = METHOD[start:METHOD.index("RLBench", start)]
    copy = [v for settings in paper.CALVIN_ABLATIONS.values() for v in settings.values()]
    copy += [x for triple in paper.BRIDGE_FUTURE_INPUT.values() for x in triple]
    assert _numbers(paragraph) == copy
    assert "Frame interval 1/2/3/4: 2.24 / 2.82 / 3.42 / 3.03" in paragraph  # the sweeps' settings, in order
    assert "(m, n) = (1,1) 2.09, (2,1) 2.80, (2,2) 3.42" in paragraph
    assert paper.calvin("stage-2 loss", "co-train (video + action)") == "2.70" and paper.bridge("zeros") == "12.1 / 2.3 / 6.5"


def test_reference_tables_are_the_method_pages():
    for name, (per_len, avg) in paper.CALVIN_REFERENCE.items():
        row = f"| {name} | " + " | ".join(f"{x:.1f}" for x in per_len) + f" | {avg:.2f} |"
        assert row in METHOD, row
    oxe = METHOD[METHOD.index("OXE offline"):METHOD.index("Ablations on CALVIN")]
    ours = [x for acc, mse, _ in paper.OXE_OFFLINE_REFERENCE.values() for x in (acc, mse)]
    octo = [octo for _, _, octo in paper.OXE_OFFLINE_REFERENCE.values()]
    assert _numbers(oxe) == ours + octo


def test_the_vidman_gpt_baseline_is_the_method_pages():
    start = METHOD.index("VidMan-GPT, the paper's own baseline")
    paragraph = METHOD[METHOD.index("on Bridge", start):METHOD.index("##", start)]
    assert _numbers(paragraph) == [x for triple in reversed(paper.BRIDGE_BACKBONE.values()) for x in triple]
    assert paper.bridge("next frame (VidMan-GPT)") == "1.5 / 46.5 / 55.2"
