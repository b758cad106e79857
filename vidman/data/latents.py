"""Pre-encoded data: VAE latents and text embeddings computed once, windows gathered per step.

Training never runs the VAE encoder or the text encoder: every camera frame of a dataset is encoded
once and cached on disk under ``$VIDMAN_CACHE`` (default ``~/.cache/vidman``), keyed by the content
identity of the camera's files (``camera_fingerprint``), the VAE's identity, the image size and, for
image augmentation, the pixel shift of a view; the cache holds one latent per frame (and view) in the
dataset's global frame order. Cameras are named by full
feature key or short name (``LeRobotMeta.camera_key``), stored as ``video`` or ``image`` features. A
dataset root is a LeRobot directory or a video index (``data.video_folder``: a ``.jsonl`` list of video
files and their instructions, no actions), read through ``video_folder.load_source``/``source_frames``.
Encoding goes episode by episode into an on-disk ``.npy`` and resumes after an interruption; a batch
is one vectorised gather (``data.windows.WindowSource``) over the memory-mapped latents, so neither
encoding nor training holds a dataset's latents or frames in memory. The tokenizer and the text
encoder are duck-typed (``encode``, ``identity``): data never imports models.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vidman.data.frames import resize_frames, shift_frames
from vidman.data.lerobot import DatasetError, LeRobotMeta, camera_files, read_columns
from vidman.data.normalize import ACTION_KEY, STATE_KEY
from vidman.data.video_folder import VideoFolder, load_source, source_frames
from vidman.data.windows import episode_bounds
from vidman.errors import InvalidInput
from vidman.io import atomic_write_text, save_json


def cache_root() -> Path:
    return Path(os.environ.get("VIDMAN_CACHE", Path.home() / ".cache" / "vidman"))


def file_identity(path: Path, edge: int = 1 << 20) -> str:
    """Content identity of a file: size, mtime and a hash of its first and last MB (cheap on GB videos)."""
    try:
        st = path.stat()
        with open(path, "rb") as f:
            h = hashlib.sha256(f.read(edge))
            if st.st_size > edge:
                f.seek(max(edge, st.st_size - edge))
                h.update(f.read(edge))
    except FileNotFoundError:
        raise DatasetError(f"missing file {path}") from None
    return f"{st.st_size}:{st.st_mtime_ns}:{h.hexdigest()[:16]}"


def file_identities(paths: list[Path], memo_path: Path) -> list[str]:
    """``file_identity`` of each file, re-read only when its (size, mtime, ctime, inode) changed since
    the last call: writing to or replacing a file changes them (ctime cannot be set back), so a start
    over a dataset of 60k per-episode videos stats them instead of reading 2 MB of each."""
    try:
        memo = json.loads(memo_path.read_text()) if memo_path.exists() else {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        memo = {}
    out, changed = [], False
    for p in paths:
        try:
            st = p.stat()
        except FileNotFoundError:
            raise DatasetError(f"missing file {p}") from None
        stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]
        rec = memo.get(str(p))
        if rec is None or rec[0] != stamp:
            memo[str(p)], changed = (rec := [stamp, file_identity(p)]), True
        out.append(rec[1])
    if changed:
        memo_path.parent.mkdir(parents=True, exist_ok=True)
        save_json(memo_path, memo)  # several runs or threads may key the same files at once
    return out


def camera_fingerprint(meta: LeRobotMeta, key: str) -> str:
    """Identity of the frames of one camera: the metadata that places them (info.json, the episodes'
    index and time spans) and the content identity of every file they are decoded from. A replaced,
    re-encoded or touched file gives a new key; a missing one is an error naming it."""
    h = hashlib.sha256(key.encode())
    h.update((Path(meta.root) / "meta" / "info.json").read_bytes())
    cols = ("length", "dataset_from_index", "dataset_to_index", f"videos/{key}/from_timestamp", f"videos/{key}/to_timestamp")
    h.update(json.dumps([[ep.get(c) for c in cols] for ep in meta.episodes]).encode())
    files = camera_files(meta, key)
    memo = cache_root() / "file_ids" / (hashlib.sha256(str(Path(meta.root).resolve()).encode()).hexdigest()[:16] + ".json")
    for f, ident in zip(files, file_identities(files, memo)):
        h.update(f"{f.relative_to(meta.root)}={ident}".encode())
    return h.hexdigest()[:16]


LATENT_DTYPES = {"float32": torch.float32, "float16": torch.float16}


def _open_latents(path: Path) -> torch.Tensor:
    """A latent file memory-mapped, not read: pages load when a batch touches them (copy-on-write, never written)."""
    return torch.from_numpy(np.load(path, mmap_mode="c"))


def encode_camera(meta: LeRobotMeta | VideoFolder, camera: str, tokenizer, image_size: int, chunk: int = 256,
                  dtype: str = "float32", shift: tuple[int, int] = (0, 0)) -> torch.Tensor:
    """Latents (N, C, h, w) of every frame of ``camera`` (full key or short name; video or image feature),
    cached per (frames' content identity, VAE, image size, dtype, shift) and returned memory-mapped.
    ``shift`` (dy, dx) encodes the frames translated by that many pixels after resizing
    (``frames.shift_frames``): one shifted view of the data for image augmentation.

    Frames are decoded episode by episode (a video index's in blocks), resized as they come, and
    encoded ``chunk`` at a time in global frame order (the same batches whatever the episode lengths),
    so memory holds at most one episode and one chunk of frames. Each chunk is written straight into an on-disk ``.npy`` and its count recorded; an
    interrupted encode continues after the last recorded chunk. ``dtype`` "float16" halves the cache;
    the default float32 keeps the latents the recorded results were trained on."""
    key = meta.camera_key(camera)
    if dtype not in LATENT_DTYPES:
        raise InvalidInput(f"latent dtype must be one of {sorted(LATENT_DTYPES)}, got {dtype!r}")
    dy, dx = (int(v) for v in shift)
    view = f"-shift{dy}_{dx}" if (dy, dx) != (0, 0) else ""
    ident = meta.identity if isinstance(meta, VideoFolder) else camera_fingerprint(meta, key)
    root = cache_root() / "latents" / ident / tokenizer.identity / f"{image_size}-{dtype}{view}"
    final = root / "latents.npy"
    if final.exists():
        return _open_latents(final)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "lock", "w") as lock:  # one writer: concurrent runs (or ranks) wait, then read its file
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not final.exists():
            _encode_into(meta, key, tokenizer, image_size, chunk, dtype, root, (dy, dx))
    return _open_latents(final)


def _encode_into(meta: LeRobotMeta | VideoFolder, key: str, tokenizer, image_size: int, chunk: int, dtype: str, root: Path,
                 shift: tuple[int, int]) -> None:
    final, partial, progress = root / "latents.npy", root / "latents.partial.npy", root / "progress.json"
    lengths = np.array([ep["length"] for ep in meta.episodes])
    starts, total = np.r_[0, np.cumsum(lengths)[:-1]], int(lengths.sum())
    done, out = 0, None
    if partial.exists() and progress.exists():
        try:
            saved = json.loads(progress.read_text())
            if saved.get("chunk") == chunk:
                out = np.lib.format.open_memmap(partial, mode="r+")
                if out.shape[0] != total or not 0 <= int(saved["frames"]) <= total:
                    raise ValueError(f"{partial} holds {out.shape[0]} frames, the dataset {total}")
                done = int(saved["frames"])
        except (ValueError, KeyError, OSError, json.JSONDecodeError):  # unreadable leftovers: start again
            done, out = 0, None
    first = int(np.searchsorted(starts, done, side="right") - 1)  # episode holding frame `done`
    skip = done - int(starts[first])  # its frames already encoded: the first `skip` frames read are dropped

    def write(z: torch.Tensor) -> None:
        nonlocal out, done
        z = z.to(LATENT_DTYPES[dtype]).numpy()
        if out is None:
            out = np.lib.format.open_memmap(partial, mode="w+", dtype=z.dtype, shape=(total, *z.shape[1:]))
        out[done : done + len(z)] = z
        out.flush()
        done += len(z)
        atomic_write_text(progress, json.dumps({"frames": done, "chunk": chunk}))  # recorded only once its latents are on disk

    pending, held = [], 0
    with torch.inference_mode():
        for _, frames in source_frames(meta, key, list(range(first, len(lengths))) if done < total else []):
            cut, skip = min(skip, len(frames)), skip - min(skip, len(frames))
            if cut == len(frames):
                continue
            # resized per block (the same values as per chunk: each frame on its own), so frames of any size mix
            pending.append(resize_frames(torch.from_numpy(frames[cut:]), image_size))  # (T, 3, S, S)
            held += len(pending[-1])
            while held >= chunk:
                buf = torch.cat(pending)
                write(tokenizer.encode(shift_frames(buf[:chunk], *shift)).float().cpu())
                pending, held = [buf[chunk:]], held - chunk
        if held:
            write(tokenizer.encode(shift_frames(torch.cat(pending), *shift)).float().cpu())
    del out
    os.replace(partial, final)
    progress.unlink()


class ConcatLatents:
    """Several datasets' memory-mapped latents as one (N, C, h, w) sequence, indexed without copying
    them all into memory (``torch.cat`` would)."""

    def __init__(self, parts: list[torch.Tensor]):
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self.parts[0].shape[1:])

    def __getitem__(self, idx) -> torch.Tensor:
        idx = torch.as_tensor(idx)
        flat = idx.reshape(-1)
        part = np.searchsorted(self.offsets, flat.numpy(), side="right") - 1
        out = torch.empty((len(flat), *self.shape[1:]), dtype=self.parts[0].dtype)
        for k in np.unique(part):
            m = torch.from_numpy(part == k)
            out[m] = self.parts[k][flat[m] - int(self.offsets[k])]
        return out.reshape(*idx.shape, *self.shape[1:])


@dataclass
class EncodedData:
    """Frames of one or more datasets, concatenated in global order, with everything pre-encoded."""

    latents: dict[str, torch.Tensor | ConcatLatents]  # camera -> (N, C, h, w), memory-mapped
    state: torch.Tensor | None  # (N, D) raw proprioception; (N, 0) when the data has none; None for video-only
    action: torch.Tensor | None  # (N, A) raw actions, None for video-only data
    task: torch.Tensor  # (N,) index into ``tasks`` / ``text``
    episode: np.ndarray  # (N,) global episode number (unique across datasets)
    ep_from: np.ndarray  # (N,) first global frame of the frame's episode
    ep_to: np.ndarray  # (N,) one past its last frame
    tasks: list[str]  # instruction text per task index
    text: torch.Tensor  # (num_tasks, L, D) text-encoder output
    text_mask: torch.Tensor  # (num_tasks, L) bool
    fps: float
    frame_sizes: dict[str, tuple[int, int]] = dataclasses.field(default_factory=dict)  # camera -> stored (H, W)
    dataset: np.ndarray | None = None  # (N,) index into ``roots`` of each frame's dataset
    roots: list[str] = dataclasses.field(default_factory=list)  # the datasets, in order
    shifted: list[dict] = dataclasses.field(default_factory=list)  # views 1.. of ``latents``: camera -> shifted frames' latents
    shifts: list[tuple[int, int]] = dataclasses.field(default_factory=lambda: [(0, 0)])  # (dy, dx) px of each view

    def __post_init__(self) -> None:
        if self.dataset is None:  # one dataset
            self.dataset = np.zeros(len(self.task), dtype=np.int64)
            self.roots = self.roots or [""]

    def __len__(self) -> int:
        return len(self.task)

    @property
    def has_state(self) -> bool:
        """Whether the data carries proprioception (``observation.state``); without it stage 2 runs without proprio."""
        return self.state is not None and self.state.shape[1] > 0

    def view(self, v: int) -> dict:
        """camera -> latents of view ``v``: 0 is the frames themselves, v >= 1 the frames shifted by ``shifts[v]``."""
        return self.latents if v == 0 else self.shifted[v - 1]

    def frames_of(self, episodes: np.ndarray) -> np.ndarray:
        """Global frame indices belonging to the given global episodes."""
        return np.flatnonzero(np.isin(self.episode, episodes))


def _vector_key(meta: LeRobotMeta, key: str) -> int:
    """Width of a 1-D vector feature, or a DatasetError naming the file and the key."""
    info = meta.root / "meta" / "info.json"
    if key not in meta.features:
        raise DatasetError(f"{info}: no feature {key!r}; features: {sorted(meta.features)}")
    ft = meta.features[key]
    if ft["dtype"] in ("video", "image", "string") or len(ft["shape"]) != 1:
        raise DatasetError(f"{info}: {key!r} must be a 1-D numeric vector, got dtype {ft['dtype']!r} shape {ft['shape']}")
    return int(ft["shape"][0])


def encode_datasets(roots, cameras, tokenizer, text_encoder, image_size: int, with_actions: bool = True,
                    latent_dtype: str = "float32", camera_maps: list[dict[str, str]] | None = None,
                    shifts: list[tuple[int, int]] | None = None) -> EncodedData:
    """Load and pre-encode every frame of ``roots`` for ``cameras`` (full keys or short names, video or
    image features) and the instructions. With actions, ``observation.state`` is optional: a run's
    datasets either all have it (same width) or none does (``EncodedData.has_state`` False). A root may
    be a video index (``video_folder.VideoFolder``: one camera, no actions) where ``with_actions`` is False.

    All datasets of one run share one fps, since the window's interval ``s`` counts dataset frames.
    ``camera_maps`` (one per dataset, from a mixture file) name each dataset's camera for a camera
    role of ``cameras`` ({"primary": "observation.images.top"}); a role a map leaves out is looked up
    by its own name. ``shifts`` (``frames.shift_offsets``; the first (0, 0)) also encodes every camera's
    frames shifted by each further offset, once each and cached: ``EncodedData.view(v)``."""
    shifts = [tuple(s) for s in (shifts or [(0, 0)])]
    if shifts[0] != (0, 0):
        raise ValueError(f"the first view must be the frames themselves, (0, 0); got shifts {shifts}")
    if camera_maps is not None and len(camera_maps) != len(roots):
        raise ValueError(f"{len(camera_maps)} camera maps for {len(roots)} datasets")
    metas = [load_source(root) for root in roots]
    names = camera_maps or [{}] * len(roots)
    dims = _check_sources(roots, metas, cameras, names, with_actions)  # every dataset, before any is encoded
    lat: dict[str, list] = {c: [] for c in cameras}
    views: list[dict[str, list]] = [{c: [] for c in cameras} for _ in shifts[1:]]
    sizes: dict[str, tuple[int, int]] = {}
    tasks: list[str] = []  # one task table across datasets, keyed by instruction text
    parts: list[dict] = []
    for i, (meta, nm) in enumerate(zip(metas, names)):
        _encode_cameras(meta, cameras, nm, tokenizer, image_size, latent_dtype, shifts, lat, views, sizes)
        parts.append(_frame_columns(meta, i, tasks, sum(len(p["lengths"]) for p in parts), with_actions, dims))
    _, ep_from, ep_to = episode_bounds(np.asarray([n for p in parts for n in p["lengths"]]))
    text, mask = text_encoder.encode(tasks)
    join = lambda parts: {c: v[0] if len(v) == 1 else ConcatLatents(v) for c, v in parts.items()}  # noqa: E731
    cat = lambda key: np.concatenate([p[key] for p in parts])  # noqa: E731
    return EncodedData(
        latents=join(lat),
        shifted=[join(v) for v in views],
        shifts=shifts,
        state=torch.cat([p["state"] for p in parts]) if with_actions else None,
        action=torch.cat([p["action"] for p in parts]) if with_actions else None,
        task=torch.as_tensor(cat("task"), dtype=torch.long),
        episode=cat("episode"),
        ep_from=ep_from,
        ep_to=ep_to,
        tasks=tasks,
        text=text.float().cpu(),
        text_mask=mask.cpu(),
        fps=float(metas[0].fps),
        frame_sizes=sizes,
        dataset=cat("owner"),
        roots=[str(r) for r in roots],
    )


def _check_sources(roots, metas, cameras, names, with_actions: bool) -> tuple[int, int] | None:
    """Refuse datasets one run cannot train on together (fps, video indexes, cameras, state/action widths);
    the (state, action) widths with actions (state 0: no observation.state), else None."""
    first, fps = roots[0], metas[0].fps
    dims = None
    for root, meta, nm in zip(roots, metas, names):
        if meta.fps != fps:
            raise InvalidInput(f"{root}: fps {meta.fps} differs from {fps} of {first}; one run trains on one fps, "
                               f"because the window's interval s counts dataset frames (resample, or train them apart)")
        if isinstance(meta, VideoFolder) and (with_actions or len(cameras) > 1):
            raise InvalidInput(f"{root}: a video index is one camera's frames, without actions or states; it trains "
                               f"stage 1 (vidman pretrain) on one camera" + (", not stage 2" if with_actions else
                               f", not the {len(cameras)} cameras {list(cameras)}"))
        for c in cameras:
            meta.camera_key(nm.get(c, c))
        if with_actions:
            d = (_vector_key(meta, STATE_KEY) if STATE_KEY in meta.features else 0, _vector_key(meta, ACTION_KEY))
            if dims is not None and d != dims:
                raise InvalidInput(f"{root}: (state, action) widths {d} differ from {dims} of {first}; one run trains "
                                   f"one state and action space (state 0 = no observation.state)")
            dims = d
    return dims


def _encode_cameras(meta, cameras, names: dict, tokenizer, image_size: int, latent_dtype: str, shifts: list,
                    lat: dict, views: list[dict], sizes: dict) -> None:
    """Append one dataset's latents of each camera (role -> its key by ``names``) to ``lat``, and of each
    shifted view to ``views``; record each camera's stored frame size (the first dataset's) in ``sizes``."""
    for c in cameras:
        key = meta.camera_key(names.get(c, c))
        sizes.setdefault(c, meta.image_size(key))
        lat[c].append(encode_camera(meta, key, tokenizer, image_size, dtype=latent_dtype))
        for view, shift in zip(views, shifts[1:]):
            view[c].append(encode_camera(meta, key, tokenizer, image_size, dtype=latent_dtype, shift=shift))


def _frame_columns(meta, index: int, tasks: list[str], ep_offset: int, with_actions: bool, dims) -> dict:
    """One dataset's per-frame columns: "task" (into ``tasks``, which gains its new instructions), "episode"
    (global, from ``ep_offset``), "owner" (``index``), "lengths" of its episodes, and with actions "action"
    and "state" ((N, 0) without observation.state)."""
    keys = ["task_index", "episode_index"]
    if with_actions:
        keys += [ACTION_KEY] + ([STATE_KEY] if dims[0] else [])
    cols = meta.read_columns(keys) if isinstance(meta, VideoFolder) else read_columns(meta, keys)
    for t in meta.tasks:
        if t not in tasks:
            tasks.append(t)
    ep = np.asarray(cols["episode_index"])  # frames are stored episode after episode
    starts = np.r_[0, np.flatnonzero(np.diff(ep)) + 1]
    lens = np.diff(np.r_[starts, len(ep)])
    out = {"task": np.asarray([tasks.index(t) for t in meta.tasks])[cols["task_index"]],
           "episode": np.repeat(np.arange(len(lens)) + ep_offset, lens), "owner": np.full(len(ep), index),
           "lengths": lens.tolist()}
    if with_actions:
        out["action"] = torch.as_tensor(np.asarray(cols[ACTION_KEY]), dtype=torch.float32).reshape(len(ep), -1)
        out["state"] = (torch.as_tensor(np.asarray(cols[STATE_KEY]), dtype=torch.float32).reshape(len(ep), -1)
                        if dims[0] else torch.zeros(len(ep), 0))
    return out


def split_episodes(data: EncodedData, val_every: int) -> tuple[np.ndarray, np.ndarray]:
    """Hold out every ``val_every``-th episode of each task, and at least one of every task with two or
    more episodes (0 = none). Returns (train, val) global episode ids."""
    eps, starts = np.unique(data.episode, return_index=True)  # one pass, not a scan per episode
    if val_every <= 0:
        return eps, eps[:0]
    first = dict(zip(eps.tolist(), starts.tolist()))
    val, count, last = [], {}, {}
    for e in eps:
        t = int(data.task[first[e]])
        count[t] = count.get(t, 0) + 1
        last[t] = e
        if count[t] % val_every == 0:
            val.append(e)
    held = {int(data.task[first[e]]) for e in val}
    val += [last[t] for t in count if t not in held and count[t] >= 2]  # every task keeps a held-out episode
    val = np.asarray(sorted(val), dtype=eps.dtype)
    return np.setdiff1d(eps, val), val
