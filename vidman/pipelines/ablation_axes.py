"""``vidman ablate``'s variant table: what each variant trains, and which axis of the paper's ablation
table (docs/METHOD.md section 2) each row belongs to, with the paper's number for it (evaluation/paper.py).

Ablation axes and what each variant changes (``VARIANTS``): two-stage vs stage-2-only; action-only
vs co-train; adapter vs no adapter vs frozen backbone; pure-noise vs zeros vs clean future latents;
frame interval 1/2/3/4 and (m, n) in {(1,1), (2,1), (2,2)} (each a stage-1 run of its own, since
the window sets the video model's frame count); the stage-1 backbone: video diffusion vs the paper's
VidMan-GPT (next-frame prediction, models/gpt.py; a stage-1 run of its own); and a plain image
behaviour-cloning baseline with
VidMan's wall-clock (stage 1 + stage 2 seconds of the same seed). ``vidman`` (two-stage, action-only,
adapter, unfrozen, pure noise, s=3, (2,2)) is the reference row of every axis, trained once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vidman.errors import InvalidInput
from vidman.evaluation.paper import bridge, calvin

@dataclass
class Variant:
    """One trained configuration; rows of several ablation axes may share it (``vidman``)."""

    name: str  # run folder under OUT/runs and the --variants name
    kind: str = "two_stage"  # "two_stage" (stage 1 -> stage 2), "stage2_only" (no video pretraining), "bc"
    window: tuple[int, int, int] = (2, 2, 3)  # (m, n, s); a non-default window gets its own stage-1 run
    finetune: dict = field(default_factory=dict)  # Stage2Config settings it changes: variant, future_input, freeze_backbone
    closed_loop: bool = True  # False: the policy cannot act without ground-truth future frames
    backbone: str = "stdit"  # stage 1's world model (Stage1Config.backbone); "gpt" gets a stage-1 run of its own

    def __post_init__(self) -> None:
        if self.kind not in ("two_stage", "stage2_only", "bc"):
            raise InvalidInput(f"Variant {self.name!r}: kind must be two_stage|stage2_only|bc, got {self.kind!r}")
        if self.backbone not in ("stdit", "gpt"):
            raise InvalidInput(f"Variant {self.name!r}: backbone must be stdit|gpt, got {self.backbone!r}")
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
    Variant("gpt", backbone="gpt"),  # VidMan-GPT: the paper's next-frame baseline, same stage 2
    Variant("bc", kind="bc"),  # last: its budget is the same seed's vidman wall-clock
]}

# The words for the reference configuration.
ALIASES = {"two_stage": "vidman", "action_only": "vidman", "adapter": "vidman", "unfrozen": "vidman",
           "noise": "vidman", "interval3": "vidman", "mn22": "vidman"}

CALVIN = "CALVIN avg len"
BRIDGE = "Bridge MSE / xyz / angle"
# (axis title, paper metric, [(variant, row label, the paper's number for that row: evaluation/paper.py)])
AXES: list[tuple[str, str, list[tuple[str, str, str]]]] = [
    ("Training stages", CALVIN, [("vidman", "two-stage (video pretraining + action stage)", calvin("pretraining", "OXE")),
                                 ("stage2_only", "stage 2 only (no video pretraining)", calvin("pretraining", "none"))]),
    ("Stage-2 objective", CALVIN, [("vidman", "action-only", calvin("stage-2 loss", "action only")),
                                   ("cotrain", "co-train (video + action loss)", calvin("stage-2 loss", "co-train (video + action)"))]),
    ("Adapter", CALVIN, [("vidman", "adapter, backbone unfrozen", calvin("adapter", "unfrozen")),
                         ("no_adapter", "no adapter (action tokens before the blocks)", calvin("adapter", "none (tokens before blocks)")),
                         ("frozen", "adapter, frozen backbone", calvin("adapter", "frozen VDT"))]),
    ("Stage-2 future input", BRIDGE, [("vidman", "pure noise", bridge("pure noise")), ("zeros", "zeros", bridge("zeros")),
                                      ("clean", "clean future latents (offline only)", bridge("clean future latents"))]),
    ("Frame interval s", CALVIN, [(name, f"s = {s}", calvin("frame interval", str(s)))
                                  for name, s in (("interval1", 1), ("interval2", 2), ("vidman", 3), ("interval4", 4))]),
    ("History / future frames (m, n)", CALVIN, [(name, f"({m}, {n})", calvin("(m, n)", f"({m},{n})"))
                                                for name, m, n in (("mn11", 1, 1), ("mn21", 2, 1), ("vidman", 2, 2))]),
    ("Stage-1 backbone", BRIDGE, [("vidman", "video diffusion (STDiT, n future frames at once)",
                                   bridge("video diffusion (VidMan)")),
                                  ("gpt", "VidMan-GPT (frame-causal, next frame only)", bridge("next frame (VidMan-GPT)"))]),
    ("Baseline", "-", [("bc", "image behaviour cloning (CNN + MSE chunk), same wall-clock", "-"), ("vidman", "VidMan", "-")]),
]


def paper_axes() -> list[dict]:
    """AXES as results.json records it (``results["paper"]``, which the result tables render)."""
    return [{"axis": a, "metric": m, "rows": rows} for a, m, rows in AXES]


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
