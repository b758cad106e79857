"""The VidMan paper's and published reference numbers (docs/METHOD.md sections 2 and 7): the one copy.

The run report (``evaluation.report``) shows them beside a run's own numbers, and ``vidman ablate``'s
table (``pipelines.ablation_axes.AXES``) puts each ablation variant's paper number in its row.
"""

from __future__ import annotations

METAWORLD_REFERENCE = {  # MT50, image-based, 50 scripted demos per task: average success
    "RT-1": 0.346, "Diffusion Policy": 0.279, "SuSIE": 0.410, "GR-1": 0.574, "VPP": 0.682,
}
OXE_OFFLINE_REFERENCE = {  # dataset: (VidMan avg xyz/angle acc %, VidMan MSE, Octo-base avg acc %)
    "Bridge": (55.4, 0.8, 49.8), "Taco Play": (66.4, 1.0, 63.8),
    "Cable Routing": (24.8, 3.3, 14.9), "Autolab UR5": (33.2, 3.4, 24.3),
}
CALVIN_REFERENCE = {  # ABC->D: success % for 1..5 tasks in a row, average length
    "GR-1": ([85.4, 71.2, 59.6, 49.7, 40.1], 3.06),
    "3D Diffuser Actor": ([93.8, 80.3, 66.2, 53.3, 41.2], 3.35),
    "VidMan": ([91.5, 76.4, 68.2, 59.2, 46.7], 3.42),
}
# The paper's ablations, in docs/METHOD.md's order. CALVIN ABC->D average length per setting:
CALVIN_ABLATIONS: dict[str, dict[str, float]] = {
    "stage-2 loss": {"co-train (video + action)": 2.70, "action only": 3.42},
    "pretraining": {"none": 2.89, "Ego4D": 3.29, "OXE": 3.42},
    "adapter": {"none (tokens before blocks)": 1.54, "frozen VDT": 2.98, "unfrozen": 3.42},
    "frame interval": {"1": 2.24, "2": 2.82, "3": 3.42, "4": 3.03},
    "(m, n)": {"(1,1)": 2.09, "(2,1)": 2.80, "(2,2)": 3.42},
}
SWEEPS = ("frame interval", "(m, n)")  # ablations over a range of one setting: one row "1 / 2 / 3 / 4" in tables
# Stage-2 future input on Bridge: (MSE, xyz accuracy %, angle accuracy %)
BRIDGE_FUTURE_INPUT: dict[str, tuple[float, float, float]] = {
    "pure noise": (4.8, 32.7, 37.6), "zeros": (12.1, 2.3, 6.5), "clean future latents": (11.2, 6.6, 0.4),
}

# Stage-1 dynamics prior on Bridge (OXE offline, the paper's Tab. 8): (MSE, xyz accuracy %, angle accuracy %)
BRIDGE_BACKBONE: dict[str, tuple[float, float, float]] = {
    "video diffusion (VidMan)": (0.8, 52.3, 58.4), "next frame (VidMan-GPT)": (1.5, 46.5, 55.2),
}


def calvin(ablation: str, setting: str) -> str:
    """A CALVIN ablation's average length as the paper prints it ('2.70')."""
    return f"{CALVIN_ABLATIONS[ablation][setting]:.2f}"


def bridge(setting: str) -> str:
    """A Bridge future-input (or backbone: ``BRIDGE_BACKBONE``) setting as 'MSE / xyz / angle' ('4.8 / 32.7 / 37.6')."""
    return " / ".join(f"{x:.1f}" for x in {**BRIDGE_FUTURE_INPUT, **BRIDGE_BACKBONE}[setting])
