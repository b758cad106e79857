"""CALVIN's raw dataset (mees/calvin) -> LeRobot v3.0 datasets, streamed frame by frame.

The raw layout of one split folder (``task_ABC_D/training``, ``.../validation``), as CALVIN's own
loader reads it (``calvin_models/calvin_agent/datasets/disk_dataset.py`` and ``dataset/README.md``
at mees/calvin fa03f01, the layout of every released split since 2022)::

    episode_0000000.npz ...           one file per frame (30 Hz): rgb_static (200, 200, 3) uint8,
                                      rgb_gripper (84, 84, 3) uint8, robot_obs (15,), scene_obs (24,),
                                      actions (7,) absolute, rel_actions (7,) relative, depth_* ...
    ep_start_end_ids.npy              (K, 2) int: first and last frame of each recorded play segment
    lang_annotations/auto_lang_ann.npy  a pickled dict: ["language"]["ann"] instructions,
                                      ["language"]["task"] task names, ["language"]["emb"] MiniLM
                                      embeddings, ["info"]["indx"] the (start, end) frames of each

``convert_calvin`` writes the language-annotated windows as episodes with their instruction (what
GR-1 and the paper train stage 2 on): frames ``start..end`` inclusive, as CALVIN's loader reads them
(``range(start, end + 1)``). ``convert_calvin_video`` writes every frame of the play segments, cut
into episodes of at most ``max_episode_frames``, as camera-only data for stage 1. Each holds one
annotated window (or one cut) in memory at a time, so memory does not grow with the split (hundreds
of GB); re-running the same call resumes after the last written episode (``LeRobotWriter(resume=True)``
and ``meta/vidman_calvin.json``, rewritten before each episode as the Meta-World collector does).

``auto_lang_ann.npy`` is read by a restricted unpickler that admits only numpy arrays, dtypes and
scalars, plain containers and strings (``read_annotations``): ``np.load(allow_pickle=True)`` would
run whatever a crafted file names.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import pickle
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vidman.errors import InvalidInput, MissingInput
from vidman.io import atomic_write_text

RECORD_FILE = "meta/vidman_calvin.json"
ANNOTATION_FILE = "auto_lang_ann.npy"
SEGMENTS_FILE = "ep_start_end_ids.npy"
PLAY_TASK = "play"  # the instruction of video-only episodes (CALVIN's unannotated play has none)
STATE_NAMES = ["tcp_x", "tcp_y", "tcp_z", "tcp_euler_x", "tcp_euler_y", "tcp_euler_z", "gripper_width",
               *[f"joint_{i}" for i in range(1, 8)], "gripper_action"]  # robot_obs (dataset/README.md)
ACTION_NAMES = ["dx", "dy", "dz", "d_euler_x", "d_euler_y", "d_euler_z", "gripper"]  # rel_actions


@dataclass
class CalvinConvertConfig:
    """How a CALVIN split becomes LeRobot datasets."""

    cameras: tuple[str, ...] = ("rgb_static", "rgb_gripper")  # the static and wrist cameras the paper trains on
    fps: int = 30  # CALVIN's control rate (calvin_env play_table_env.yaml: control_freq 30)
    codec: str = "h264"  # the writer's video codec
    lang_folder: str = "lang_annotations"  # CALVIN's default annotation folder (others: relabelled ones)
    max_episode_frames: int = 1000  # video-only data: play segments are cut into episodes of at most this
    limit: int | None = None  # convert only the first N windows / cuts (a quick look at a split)

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        if not self.cameras or any(not c.startswith("rgb_") for c in self.cameras):
            raise InvalidInput(f"cameras must be CALVIN rgb keys such as rgb_static,rgb_gripper; got {self.cameras}")
        if self.fps < 1 or self.max_episode_frames < 1 or (self.limit is not None and self.limit < 1):
            raise InvalidInput(f"fps, max_episode_frames and limit must be positive; got {self.fps}, "
                               f"{self.max_episode_frames}, {self.limit}")


@dataclass(frozen=True)
class Annotation:
    """One language-annotated window of a split: frames start..end inclusive."""

    index: int  # position in auto_lang_ann.npy
    start: int
    end: int
    instruction: str
    task: str  # CALVIN's task name, e.g. "open_drawer"

    @property
    def length(self) -> int:
        return self.end - self.start + 1


# ------------------------------------------------------------------------- the restricted unpickler
# (module, name) pairs a numpy .npy of a dict may reference: arrays, dtypes and scalars. Containers,
# strings and numbers are pickle opcodes, not globals, so they need no entry.
_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("_codecs", "encode"),  # protocol-2 pickles (numpy < 1.17 or Python 2) carry array bytes this way
}


class _ArrayUnpickler(pickle.Unpickler):
    def __init__(self, file, where: str):
        super().__init__(file, encoding="latin1")
        self.where = where

    def find_class(self, module: str, name: str):
        if (module, name) not in _NUMPY_GLOBALS:
            raise InvalidInput(f"{self.where}: refusing to unpickle {module}.{name}: only numpy arrays, dtypes, "
                               "plain containers and strings are read from a CALVIN annotation file")
        for mod in (module, module.replace("numpy.core", "numpy._core"), module.replace("numpy._core", "numpy.core")):
            try:
                return getattr(importlib.import_module(mod), name)
            except (ImportError, AttributeError):
                continue
        raise InvalidInput(f"{self.where}: {module}.{name} does not exist in numpy {np.__version__}")


def load_pickled_npy(path: str | Path):
    """The object a ``np.save(..., allow_pickle=True)`` file holds, read with the restricted unpickler
    (a 0-d object array gives its item)."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise MissingInput(f"{path} not found") from None
    with f:
        try:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read_header(f)
        except ValueError as e:
            raise InvalidInput(f"{path} is not a .npy file: {e}") from None
        if not dtype.hasobject:
            return np.load(path, allow_pickle=False)
        try:
            arr = _ArrayUnpickler(f, str(path)).load()
        except InvalidInput:
            raise
        except Exception as e:  # a truncated or corrupt pickle
            raise InvalidInput(f"{path}: cannot read its pickled content ({type(e).__name__}: {e})") from None
    return arr.item() if isinstance(arr, np.ndarray) and arr.shape == () else arr


def read_annotations(split: str | Path, lang_folder: str = "lang_annotations") -> list[Annotation]:
    """The language-annotated windows of a split, in the file's order."""
    path = Path(split) / lang_folder / ANNOTATION_FILE
    data = load_pickled_npy(path)
    try:
        texts, tasks, spans = data["language"]["ann"], data["language"]["task"], data["info"]["indx"]
    except (KeyError, TypeError, IndexError):
        raise InvalidInput(f"{path}: expected a dict with ['language']['ann'], ['language']['task'] and "
                           f"['info']['indx'] (CALVIN's layout), got {_describe(data)}") from None
    if not (len(texts) == len(tasks) == len(spans)):
        raise InvalidInput(f"{path}: {len(texts)} instructions, {len(tasks)} tasks and {len(spans)} index pairs; "
                           "they must be as many")
    out = []
    for i, (text, task, span) in enumerate(zip(texts, tasks, spans)):
        try:
            start, end = (int(x) for x in span)
        except (TypeError, ValueError):
            raise InvalidInput(f"{path}: ['info']['indx'][{i}] is {span!r}, not a (start, end) pair") from None
        if not isinstance(text, str) or not text or end < start or start < 0:
            raise InvalidInput(f"{path}: annotation {i} has instruction {text!r} and frames ({start}, {end})")
        out.append(Annotation(i, start, end, text, str(task)))
    return out


def _describe(x) -> str:
    return f"keys {sorted(map(str, x))}" if isinstance(x, dict) else type(x).__name__


def read_segments(split: str | Path) -> np.ndarray:
    """(K, 2) first and last frame of each play segment (ep_start_end_ids.npy)."""
    path = Path(split) / SEGMENTS_FILE
    if not path.exists():
        raise MissingInput(f"{path} not found: is {split} a CALVIN split folder (training/ or validation/)?")
    seg = np.load(path, allow_pickle=False)
    if seg.ndim != 2 or seg.shape[1] != 2 or (seg[:, 1] < seg[:, 0]).any():
        raise InvalidInput(f"{path}: expected (K, 2) start/end frame pairs, got shape {seg.shape}")
    return seg[np.argsort(seg[:, 0])].astype(np.int64)


# ------------------------------------------------------------------------- frames
class FrameFiles:
    """The per-frame files of a split: CALVIN's naming (``episode_0000123.npz``), or the pattern of the
    first .npz found, as CALVIN's ``lookup_naming_pattern`` does."""

    def __init__(self, split: str | Path, probe: int):
        self.split = Path(split)
        if not self.split.is_dir():
            raise MissingInput(f"CALVIN split folder {self.split} not found")
        self.prefix, self.digits = "episode_", 7
        if not self.path(probe).exists():
            first = next((e.name for e in os.scandir(self.split) if e.name.endswith(".npz")), None)
            if first is None:
                hint = " (it holds training/: pass that folder)" if (self.split / "training").is_dir() else ""
                raise MissingInput(f"{self.split}: no per-frame .npz files{hint}")
            digits = re.findall(r"\d+", first)[-1]
            self.prefix, self.digits = first[: first.rindex(digits)], len(digits)

    def path(self, i: int) -> Path:
        return self.split / f"{self.prefix}{i:0{self.digits}d}.npz"

    def read(self, i: int, keys: list[str]) -> dict[str, np.ndarray]:
        """The arrays ``keys`` of frame i (an npz reads only the members asked for)."""
        path = self.path(i)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in keys if k not in z.files]
                if missing:
                    raise InvalidInput(f"{path}: no {missing}; it holds {sorted(z.files)}")
                return {k: z[k] for k in keys}
        except FileNotFoundError:
            raise MissingInput(f"{path} not found: frame {i} of {self.split} is missing") from None


def _window(frames: FrameFiles, start: int, end: int, columns: dict[str, str]) -> dict[str, np.ndarray]:
    """{feature: (T, ...)} of frames start..end inclusive; ``columns``: feature -> npz key."""
    rows = [frames.read(i, list(columns.values())) for i in range(start, end + 1)]
    return {feat: np.stack([r[key] for r in rows]) for feat, key in columns.items()}


# ------------------------------------------------------------------------- conversion
def _columns(cfg: CalvinConvertConfig, actions: bool) -> dict[str, str]:
    cols = {f"observation.images.{c}": c for c in cfg.cameras}
    if actions:
        cols |= {"observation.state": "robot_obs", "observation.environment_state": "scene_obs", "action": "rel_actions"}
    return cols


def _features(sample: dict[str, np.ndarray], where: Path) -> dict:
    feats = {}
    for key, x in sample.items():
        if key.startswith("observation.images."):
            if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3:
                raise InvalidInput(f"{where}: {key.split('.')[-1]} must be uint8 (H, W, 3) frames, got {x.dtype} {x.shape[1:]}")
            feats[key] = {"dtype": "video", "shape": list(x.shape[1:]), "names": ["height", "width", "channels"]}
        else:
            names = {"observation.state": STATE_NAMES, "action": ACTION_NAMES}.get(key)
            width = x.shape[1]
            feats[key] = {"dtype": "float32", "shape": [width], "names": names if names and len(names) == width else None}
    if "action" in feats and feats["action"]["shape"] != [7]:
        raise InvalidInput(f"{where}: rel_actions must be 7-D (CALVIN's), got {feats['action']['shape']}")
    return feats


def _record(out: Path, settings: dict, resume: bool) -> dict:
    path = out / RECORD_FILE
    if not resume or not path.exists():
        return {"format": "vidman_calvin", "complete": False, **settings, "episodes": []}
    record = json.loads(path.read_text())
    for k, v in settings.items():
        if record.get(k) != v:
            raise InvalidInput(f"cannot resume {out}: {k} was {record.get(k)!r}, now {v!r} ({path}); "
                               "use the same arguments or a new output directory")
    return record


def _write(out: Path, episodes: list[tuple[int, int, str, dict]], cfg: CalvinConvertConfig, frames: FrameFiles,
           actions: bool, settings: dict, progress: bool, desc: str) -> dict:
    """Write ``episodes`` ((start, end, instruction, record entry)) as a LeRobot dataset at ``out``;
    resumes an interrupted run, returns at once for a finished one with the same settings."""
    from vidman.data.lerobot import INCOMPLETE_MARKER, LeRobotWriter

    cols = _columns(cfg, actions)
    if (out / RECORD_FILE).exists() and not (out / INCOMPLETE_MARKER).exists():
        record = _record(out, settings, resume=True)
        if record.get("complete"):
            return {**record["summary"], "resumed": "already complete"}
    first = _window(frames, episodes[0][0], episodes[0][0], cols)
    resume = (out / INCOMPLETE_MARKER).exists()
    writer = LeRobotWriter(out, fps=cfg.fps, features=_features(first, frames.path(episodes[0][0])),
                           robot_type="franka_calvin", codec=cfg.codec, resume=resume)
    record = _record(out, settings, resume)
    record["episodes"] = record["episodes"][: writer.num_episodes]
    done = writer.num_episodes
    total = sum(e - s + 1 for s, e, _, _ in episodes)
    start_time = time.perf_counter()
    from tqdm.auto import tqdm

    bar = tqdm(total=total, initial=sum(e - s + 1 for s, e, _, _ in episodes[:done]), unit="frame", desc=desc,
               disable=not progress, dynamic_ncols=True)
    try:
        for start, end, text, entry in episodes[done:]:
            data = _window(frames, start, end, cols)
            record["episodes"].append({"episode_index": writer.num_episodes, **entry})
            atomic_write_text(out / RECORD_FILE, json.dumps(record, indent=1))  # before: resume cuts back to the writer's
            writer.add_episode(data, task=text)
            bar.update(end - start + 1)
        writer.finalize()
    finally:
        bar.close()
    seconds = time.perf_counter() - start_time
    record["complete"] = True
    record["summary"] = {"out": str(out), "episodes": writer.num_episodes, "frames": writer.num_frames,
                         "tasks": len({e.get("task", PLAY_TASK) for e in record["episodes"]}),
                         "seconds": round(seconds, 3)}
    atomic_write_text(out / RECORD_FILE, json.dumps(record, indent=1))
    return record["summary"]


def _split_folder(split: str | Path) -> Path:
    split = Path(split)
    if not (split / SEGMENTS_FILE).exists() and (split / "training").is_dir():
        raise MissingInput(f"{split} holds a whole CALVIN task (training/, validation/): pass {split / 'training'}")
    return split


def _settings(split: Path, cfg: CalvinConvertConfig, kind: str) -> dict:
    return {"kind": kind, "source": str(split.resolve()), "config": json.loads(json.dumps(dataclasses.asdict(cfg)))}


def convert_calvin(split: str | Path, out: str | Path, cfg: CalvinConvertConfig | None = None, *,
                   all_frames_video: str | Path | None = None, progress: bool = True) -> dict:
    """The annotated windows of a CALVIN split as a LeRobot v3.0 dataset at ``out`` (one episode per
    window: its instruction as the task; ``observation.state`` robot_obs (15), ``observation.environment_state``
    scene_obs (24), ``action`` rel_actions (7), the cameras as videos); with ``all_frames_video``, also every
    frame as camera-only data there (``convert_calvin_video``). Returns a summary of each."""
    cfg = cfg or CalvinConvertConfig()
    split = _split_folder(split)
    anns = read_annotations(split, cfg.lang_folder)
    if not anns:
        raise InvalidInput(f"{split / cfg.lang_folder / ANNOTATION_FILE}: no annotated windows")
    anns = anns[: cfg.limit] if cfg.limit else anns
    frames = FrameFiles(split, anns[0].start)
    episodes = [(a.start, a.end, a.instruction, {"annotation": a.index, "task": a.task, "start": a.start, "end": a.end,
                                                 "instruction": a.instruction}) for a in anns]
    summary = {"windows": _write(Path(out), episodes, cfg, frames, True, _settings(split, cfg, "windows"), progress,
                                 "calvin windows")}
    if all_frames_video is not None:
        summary["video"] = convert_calvin_video(split, all_frames_video, cfg, progress=progress)
    return summary


def video_cuts(segments: np.ndarray, max_frames: int) -> list[tuple[int, int]]:
    """Each play segment (first, last) cut into consecutive (start, end) pieces of at most ``max_frames``."""
    return [(s, min(s + max_frames - 1, int(last))) for first, last in segments
            for s in range(int(first), int(last) + 1, max_frames)]


def convert_calvin_video(split: str | Path, out: str | Path, cfg: CalvinConvertConfig | None = None, *,
                         progress: bool = True) -> dict:
    """Every frame of a split's play segments as camera-only episodes (task ``PLAY_TASK``) for stage 1."""
    cfg = cfg or CalvinConvertConfig()
    split = _split_folder(split)
    cuts = video_cuts(read_segments(split), cfg.max_episode_frames)
    cuts = cuts[: cfg.limit] if cfg.limit else cuts
    frames = FrameFiles(split, cuts[0][0])
    episodes = [(s, e, PLAY_TASK, {"start": s, "end": e}) for s, e in cuts]
    return _write(Path(out), episodes, cfg, frames, False, _settings(split, cfg, "video"), progress, "calvin video")
