"""Typed configuration shared by the data side and the model side.

The window (which frames and actions a training sample holds) is defined once here, so the dataset
that loads frames and the model that consumes them cannot disagree (cf. lerobot's
``action_delta_indices``). Model-family configs live beside their model (``vidman/models/*.py``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from vidman.errors import InvalidInput


@dataclass
class WindowConfig:
    """One training sample: m history frames, n future frames every s steps, an h-step action chunk."""

    history: int = 2  # m: frames the policy has seen (paper default 2)
    future: int = 2  # n: frames the world model predicts (paper default 2)
    interval: int = 3  # s: environment steps between sampled frames (paper: 3 is best)
    chunk: int = 10  # h: action-chunk length / number of action tokens (CALVIN: 10)
    cameras: tuple[str, ...] = ("corner",)  # cameras the video model sees, stacked along time
    wrist_cameras: tuple[str, ...] = ()  # extra stage-2-only observation cameras (paper: wrist)
    state_key: str = "observation.state"  # proprioception feature
    action_key: str = "action"  # action feature

    def __post_init__(self) -> None:
        for name in ("history", "interval", "chunk"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"WindowConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.future < 0:
            raise InvalidInput(f"WindowConfig.future must be >= 0, got {self.future}")
        if not self.cameras:
            raise InvalidInput("WindowConfig.cameras must name at least one camera")
        self.cameras = tuple(self.cameras)
        self.wrist_cameras = tuple(self.wrist_cameras)

    @property
    def num_frames(self) -> int:
        """Frames per camera in one sample (m + n)."""
        return self.history + self.future

    @property
    def frame_offsets(self) -> list[int]:
        """Frame offsets relative to the current frame (offset 0 = the newest history frame)."""
        return [(i - self.history + 1) * self.interval for i in range(self.num_frames)]

    @property
    def action_offsets(self) -> list[int]:
        """Action offsets relative to the current frame: the chunk starts now."""
        return list(range(self.chunk))

    def delta_timestamps(self, fps: float) -> dict[str, list[float]]:
        """The same window in lerobot's ``delta_timestamps`` form (seconds), for the generic reader."""
        d = {f"observation.images.{c}": [o / fps for o in self.frame_offsets] for c in self.cameras}
        for c in self.wrist_cameras:
            d[f"observation.images.{c}"] = [0.0]
        d[self.action_key] = [o / fps for o in self.action_offsets]
        return d


def to_dict(cfg: Any) -> dict:
    """A dataclass (possibly nested) as a JSON-ready dict; tuples become lists."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type, d: dict) -> Any:
    """Rebuild a (possibly nested) config dataclass from ``to_dict`` output; unknown keys raise."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(names)
    if unknown:
        raise InvalidInput(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    kwargs = {}
    hints = _resolved_hints(cls)
    for k, v in d.items():
        sub = _dataclass_in(hints.get(k))
        if sub is not None and isinstance(v, dict):
            v = from_dict(sub, v)
        elif isinstance(v, list) and "tuple" in str(hints.get(k)):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kwargs[k] = v
    return cls(**kwargs)


def _dataclass_in(hint) -> type | None:
    """The dataclass a field holds: ``X`` for hints ``X`` and ``X | None``."""
    import typing

    if dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        if dataclasses.is_dataclass(arg):
            return arg
    return None


def _resolved_hints(cls: type) -> dict:
    import typing

    try:
        return typing.get_type_hints(cls)
    except Exception:  # pragma: no cover - forward refs that cannot resolve
        return {}


__all__ = ["WindowConfig", "to_dict", "from_dict", "field"]
