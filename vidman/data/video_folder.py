"""A folder of video files as a stage-1 dataset: a JSON Lines index, one episode a line.

Raw footage has no actions, states or LeRobot metadata; stage 1 needs only its frames and what is
being done in them. The index (a file whose name ends in ``.jsonl``) holds one JSON object a line::

    {"path": "clips/pour_01.mp4", "instruction": "pour the water into the cup"}
    {"path": "clips/pour_02.mp4", "instruction": "pour the water into the cup", "camera": "primary"}

- ``path``: the video, relative to the folder of the index (an absolute path is taken as it is), in
  any container and codec PyAV decodes. One video is one episode, read whole.
- ``instruction``: the episode's task text, not empty.
- ``camera`` (optional): the camera role the video shows. An index is one view: its lines name one
  camera or none. Without a name, the videos stand for whichever single camera the run trains on.

Frames are decoded with PyAV (``video.iter_decode``) and resized by the one frame policy
(``frames.resize_frames``) as they are encoded into the latent cache (``latents.encode_camera``), so
videos of different frame sizes mix; the videos of one index share one frame rate. Loading an index
checks every line and decodes every video once to count its frames (``video.scan``). The counts are
kept under ``$VIDMAN_CACHE/video_index``, keyed by each video's content identity
(``latents.file_identities``: size, mtime and a hash of its first and last MB), and that identity also
keys the latent cache, so a replaced or re-encoded video is scanned and encoded again.

``load_source`` opens a dataset root of either kind (a LeRobot directory, an index) and
``source_frames`` reads its frames: the latent cache, VAE training and video prediction read through them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vidman.data import video as _video
from vidman.data.lerobot import DatasetError, LeRobotMeta, iter_frames
from vidman.io import save_json

INDEX_KEYS = ("path", "instruction", "camera")
EXAMPLE = '{"path": "clips/a.mp4", "instruction": "open the drawer"}'
BLOCK = 64  # frames a read yields at most: memory holds a block of a long video, not the video
SCAN_VERSION = "video-index-1"  # in every identity: a change of what a scan records re-keys the caches


def is_video_index(root: str | Path) -> bool:
    """Whether a dataset root names a video index (a ``.jsonl`` file) rather than a LeRobot directory."""
    return Path(root).suffix == ".jsonl"


@dataclass
class VideoFolder:
    """An index and its videos, checked and scanned; read like a LeRobot dataset of one camera."""

    root: Path  # the index file
    paths: list[Path]  # episode -> its video
    lines: list[int]  # episode -> its line in the index (from 1)
    instructions: list[str]  # episode -> its task text
    camera: str | None  # the camera role the lines name; None: any single camera
    episodes: list[dict]  # episode -> {"length": frames}, as LeRobotMeta.episodes
    sizes: list[tuple[int, int]]  # episode -> (H, W) of its frames
    fps: float
    identity: str  # content identity of every frame (keys the latent cache)

    @classmethod
    def load(cls, index: str | Path) -> VideoFolder:
        from vidman.data.latents import cache_root, file_identities  # latents imports this module

        index = Path(index)
        rows = _read_index(index)
        camera = _one_camera(index, rows)
        paths = [_video_path(index, n, raw) for n, raw, _, _ in rows]
        key = hashlib.sha256(str(index.resolve()).encode()).hexdigest()[:16]
        ids = file_identities(paths, cache_root() / "file_ids" / f"{key}.json")
        scans = _scans(index, rows, paths, ids, cache_root() / "video_index" / f"{key}.json")
        fps = _one_fps(index, rows, scans)
        identity = hashlib.sha256("\n".join([SCAN_VERSION, *ids]).encode()).hexdigest()[:16]
        return cls(index, paths, [r[0] for r in rows], [r[2] for r in rows], camera,
                   [{"length": s["frames"]} for s in scans], [(s["height"], s["width"]) for s in scans], fps, identity)

    # what the latent cache, VAE training and video prediction read (LeRobotMeta's names)
    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(self.instructions))

    @property
    def total_episodes(self) -> int:
        return len(self.episodes)

    @property
    def total_frames(self) -> int:
        return sum(e["length"] for e in self.episodes)

    @property
    def rgb_camera_keys(self) -> list[str]:
        return [self.camera or "video"]

    def camera_key(self, camera: str) -> str:
        """The index's one view for a camera role: its lines' ``camera``, or any name when they give none."""
        if self.camera is not None and camera != self.camera:
            raise DatasetError(f"{self.root}: its videos are camera {self.camera!r} (the \"camera\" of its lines), not "
                               f"{camera!r}; train with --cameras {self.camera}, or map the role in a mixture file: "
                               f"\"cameras\": {{\"{camera}\": \"{self.camera}\"}}")
        return self.camera or camera

    def image_size(self, key: str) -> tuple[int, int]:
        """(H, W) of the first video's frames (the others may differ: each is resized to the model's square)."""
        return self.sizes[0]

    def where(self, e: int) -> str:
        return f"{self.root} line {self.lines[e]} ({self.paths[e]})"

    def read_columns(self, keys: list[str]) -> dict[str, np.ndarray]:
        """Per-frame ``task_index``, ``episode_index``, ``frame_index`` in episode order; an index has nothing else."""
        lengths = [e["length"] for e in self.episodes]
        tasks = self.tasks
        cols = {"episode_index": lambda: np.repeat(np.arange(len(lengths)), lengths),
                "task_index": lambda: np.repeat([tasks.index(t) for t in self.instructions], lengths),
                "frame_index": lambda: np.concatenate([np.arange(n) for n in lengths])}
        missing = [k for k in keys if k not in cols]
        if missing:
            raise DatasetError(f"{self.root}: a video index holds frames and instructions only, no {missing}; it trains "
                               "stage 1 (vidman pretrain), not stage 2")
        return {k: cols[k]().astype(np.int64) for k in keys}

    def iter_frames(self, key: str | None = None, episodes: list[int] | None = None):
        """Yield (episode, uint8 (T, H, W, 3)) blocks of at most ``BLOCK`` frames, episode after episode."""
        for e in range(len(self.episodes)) if episodes is None else episodes:
            n, block = 0, []
            try:
                for frame in _video.iter_decode(self.paths[e]):
                    if frame.shape[:2] != self.sizes[e]:
                        raise DatasetError(f"{self.where(e)}: frame {n} is {frame.shape[0]}x{frame.shape[1]}, the "
                                           f"index was scanned at {self.sizes[e][0]}x{self.sizes[e][1]}")
                    block.append(frame)
                    n += 1
                    if len(block) == BLOCK:
                        yield e, np.stack(block)
                        block = []
            except _video.VideoError as err:
                raise DatasetError(f"{self.where(e)}: {err}") from err
            if block:
                yield e, np.stack(block)
            if n != self.episodes[e]["length"]:
                raise DatasetError(f"{self.where(e)}: decodes to {n} frames, {self.episodes[e]['length']} when it "
                                   "was scanned; was it rewritten while training read it?")


def load_source(root: str | Path) -> LeRobotMeta | VideoFolder:
    """A dataset root opened: a video index (``.jsonl``) or a LeRobot dataset directory."""
    return VideoFolder.load(root) if is_video_index(root) else LeRobotMeta.load(root)


def source_frames(src: LeRobotMeta | VideoFolder, key: str, episodes: list[int] | None = None):
    """Yield (episode, uint8 (T, H, W, 3)) in episode order: a LeRobot dataset's episodes whole
    (``lerobot.iter_frames``), an index's videos in blocks (``VideoFolder.iter_frames``)."""
    return src.iter_frames(key, episodes) if isinstance(src, VideoFolder) else iter_frames(src, key, episodes)


# -- the index ------------------------------------------------------------------------------------

def _read_index(index: Path) -> list[tuple[int, str, str, str | None]]:
    """(line, path as written, instruction, camera) of every line, or a DatasetError naming the line and key."""
    if not index.is_file():
        raise DatasetError(f"no such video index {index} (a .jsonl file, one video a line: {EXAMPLE})")
    try:
        text = index.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DatasetError(f"{index}: not UTF-8 text ({e})") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        at = f"{index} line {n}"
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{at}: not valid JSON ({e.msg}, column {e.colno}); a line is one object: {EXAMPLE}") from None
        if not isinstance(obj, dict):
            raise DatasetError(f"{at}: a JSON {type(obj).__name__}, not an object such as {EXAMPLE}")
        unknown = sorted(set(obj) - set(INDEX_KEYS))
        if unknown:
            raise DatasetError(f"{at}: unknown key {unknown[0]!r}; a line's keys are \"path\", \"instruction\" and, "
                               "optionally, \"camera\"")
        for key in ("path", "instruction"):
            if key not in obj:
                raise DatasetError(f"{at}: no {key!r}; a line is one object such as {EXAMPLE}")
        for key in INDEX_KEYS:
            if key in obj and not (isinstance(obj[key], str) and obj[key].strip()):
                what = "an empty instruction" if key == "instruction" else f"{key!r} {obj[key]!r}"
                raise DatasetError(f"{at}: {what}; {key!r} must be a non-empty string")
        rows.append((n, obj["path"], obj["instruction"], obj.get("camera")))
    if not rows:
        raise DatasetError(f"{index} lists no videos (one JSON object a line: {EXAMPLE})")
    return rows


def _one_camera(index: Path, rows) -> str | None:
    first = rows[0]
    for n, _, _, camera in rows[1:]:
        if camera != first[3]:
            raise DatasetError(f"{index} line {n}: camera {camera!r}, but line {first[0]} has {first[3]!r}; an index "
                               "is one view, so every line names the same camera or none (one index per camera)")
    return first[3]


def _video_path(index: Path, n: int, raw: str) -> Path:
    path = index.parent / raw  # an absolute `raw` stays itself
    if not path.is_file():
        raise DatasetError(f"{index} line {n}: \"path\" {raw!r}: no such file {path} (paths are relative to the index's folder)")
    return path


def _scans(index: Path, rows, paths: list[Path], ids: list[str], memo_path: Path) -> list[dict]:
    """``video.scan`` of every video, re-run only for videos whose content identity is new."""
    try:
        memo = json.loads(memo_path.read_text()) if memo_path.exists() else {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        memo = {}
    out, changed = [], False
    for (n, raw, _, _), path, ident in zip(rows, paths, ids):
        if f"{SCAN_VERSION}:{ident}" not in memo:
            try:
                memo[f"{SCAN_VERSION}:{ident}"] = _video.scan(path)
            except _video.VideoError as e:
                raise DatasetError(f"{index} line {n}: \"path\" {raw!r}: {e}") from None
            changed = True
        out.append(memo[f"{SCAN_VERSION}:{ident}"])
    if changed:
        memo_path.parent.mkdir(parents=True, exist_ok=True)
        save_json(memo_path, memo)
    return out


def _one_fps(index: Path, rows, scans: list[dict]) -> float:
    """The index's frame rate: every video's, to a thousandth (a whole number where it is one)."""
    rates = [round(s["fps"], 3) for s in scans]
    for (n, raw, _, _), fps in zip(rows, rates):
        if fps <= 0:
            raise DatasetError(f"{index} line {n}: \"path\" {raw!r} has no frame rate; re-encode it with one (ffmpeg -r)")
        if abs(fps - rates[0]) > 1e-3:
            raise DatasetError(f"{index} line {n}: \"path\" {raw!r} runs at {fps:g} fps, line {rows[0][0]}'s video at "
                               f"{rates[0]:g}; the videos of an index share one frame rate (the window's interval "
                               "counts frames): re-encode it (ffmpeg -r) or index it apart")
    return float(round(rates[0])) if abs(rates[0] - round(rates[0])) < 1e-3 else rates[0]
