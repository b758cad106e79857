"""What a training run reads: one typed dataset spec, parsed once and passed as one object.

``DataSpec.parse(["A:0.6", "org/name@rev:0.4"])`` or ``DataSpec.parse(["MIX.json"])`` turns the
``--data`` words into ``DatasetEntry`` rows: the spec as given, its local root (a hub id resolved
through the hub cache, a video index as itself), its sampling weight, its camera roles and its
gripper convention. The stages read ``roots``, ``weights``, ``camera_maps`` and ``grippers`` from it;
a list of local roots is a spec too (``DataSpec.of``).

A mixture file::

    {"datasets": [{"data": DIR or org/name or INDEX.jsonl, "weight": 0.6, "cameras": {ROLE: KEY},
                   "gripper": {"index": 6, "open": 1.0, "closed": 0.0}}]}
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from vidman.errors import InvalidInput


@dataclass(frozen=True)
class DatasetEntry:
    spec: str  # as the user gave it: DIR, org/name[@revision], INDEX.jsonl
    root: str  # the local path it resolves to
    weight: float | None = None  # probability of drawing it (None: frames uniformly over the datasets)
    cameras: dict[str, str] = field(default_factory=dict)  # camera role -> this dataset's camera key
    gripper: dict | None = None  # {"index", "open", "closed"}: its gripper convention in a weighted mixture


@dataclass(frozen=True)
class DataSpec:
    entries: tuple[DatasetEntry, ...]
    mixture_file: str | None = None  # the file it came from, if any

    def __post_init__(self) -> None:
        if not self.entries:
            raise InvalidInput("--data: no dataset given")
        given = [e.weight is not None for e in self.entries]
        if any(given) and not all(given):
            where = self.mixture_file or "--data"
            raise InvalidInput(f"{where}: give a weight to every dataset or to none (DIR:0.6 DIR2:0.4), got "
                               f"{[e.spec for e in self.entries]}")
        for e in self.entries:
            if e.weight is not None and not e.weight >= 0:
                raise InvalidInput(f"{self.mixture_file or '--data'}: {e.spec}: a weight is a non-negative number, "
                                   f"got {e.weight!r}")
        if any(e.gripper for e in self.entries) and not all(given):
            raise InvalidInput(f"{self.mixture_file or '--data'}: gripper conventions apply to a weighted mixture "
                               "(each dataset its own statistics)")

    # -- what the stages read ----------------------------------------------------------------------
    @property
    def roots(self) -> list[str]:
        return [e.root for e in self.entries]

    @property
    def specs(self) -> list[str]:
        """The datasets as given, without their weights."""
        return [e.spec for e in self.entries]

    @property
    def weights(self) -> list[float] | None:
        """Per-dataset sampling weights, or None (frames uniformly across the datasets)."""
        return [float(e.weight) for e in self.entries] if self.entries[0].weight is not None else None

    @property
    def camera_maps(self) -> list[dict[str, str]] | None:
        """Each dataset's camera for each role (a mixture file's), or None."""
        return [dict(e.cameras) for e in self.entries] if self.mixture_file else None

    @property
    def grippers(self) -> list[dict | None] | None:
        """Each dataset's gripper convention, or None when no dataset has one."""
        return [e.gripper for e in self.entries] if any(e.gripper for e in self.entries) else None

    @property
    def is_mixture(self) -> bool:
        return self.mixture_file is not None or self.weights is not None

    def plain(self, command: str) -> "DataSpec":
        """This spec, refused (naming ``command``) if it is a weighted mixture or a mixture file."""
        if self.mixture_file:
            raise InvalidInput(f"a mixture file is for pretrain and finetune; {command} takes a dataset")
        if self.weights is not None:
            raise InvalidInput(f"--data weights are for pretrain and finetune; {command} takes plain datasets")
        return self

    # -- construction ------------------------------------------------------------------------------
    @classmethod
    def of(cls, data, weights: list[float] | None = None, grippers: list[dict | None] | None = None) -> "DataSpec":
        """A spec of local roots (a list of paths or one path; a DataSpec is returned as it is), with
        optional per-dataset ``weights`` and gripper conventions."""
        if isinstance(data, DataSpec):
            return data
        roots = [data] if isinstance(data, (str, Path)) else list(data)
        for name, values in (("weights", weights), ("grippers", grippers)):
            if values is not None and len(values) != len(roots):
                raise InvalidInput(f"{len(values)} {name} for {len(roots)} datasets {roots}")
        return cls(tuple(DatasetEntry(str(r), str(r), None if weights is None else float(weights[i]),
                                      gripper=None if grippers is None else grippers[i]) for i, r in enumerate(roots)))

    @classmethod
    def parse(cls, words: list[str] | str) -> "DataSpec":
        """``--data`` as given: one mixture file MIX.json, or DIR / org/name[@rev] / INDEX.jsonl entries,
        each optionally ``:WEIGHT`` (all or none)."""
        words = [words] if isinstance(words, str) else list(words)
        if len(words) == 1 and words[0].endswith(".json") and Path(words[0]).is_file():
            return cls.from_mixture_file(words[0])
        entries = []
        for word in words:
            spec, weight = _split_weight(word)
            entries.append(DatasetEntry(spec, resolve_root(spec), weight))
        return cls(tuple(entries))

    @classmethod
    def from_mixture_file(cls, path: str | Path) -> "DataSpec":
        try:
            rows = json.loads(Path(path).read_text())["datasets"]
            entries = tuple(DatasetEntry(str(r["data"]), resolve_root(str(r["data"])),
                                         None if r.get("weight") is None else float(r["weight"]),
                                         dict(r.get("cameras") or {}), dict(r["gripper"]) if r.get("gripper") else None)
                            for r in rows)
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError, ValueError) as e:
            raise InvalidInput(f"{path}: a mixture file is {{\"datasets\": [{{\"data\": DIR, \"weight\": W, \"cameras\": "
                               f"{{ROLE: KEY}}}}, ...]}} ({type(e).__name__}: {e})") from None
        return cls(entries, mixture_file=str(path))


def _split_weight(word: str) -> tuple[str, float | None]:
    """``DIR:0.6`` -> ("DIR", 0.6); a word without a numeric tail has no weight."""
    head, sep, tail = word.rpartition(":")
    if not (sep and head):
        return word, None
    try:
        return head, float(tail)
    except ValueError:
        return word, None


def resolve_root(spec: str) -> str:
    """The local root of one dataset spec: a directory or video index as it is, a hub id through the hub cache."""
    from vidman.data.hub import resolve_dataset

    return str(resolve_dataset(spec))
