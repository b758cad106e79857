"""Small on-disk helpers shared by every package: atomic writes and self-describing model directories."""

from __future__ import annotations

import json
import os
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from vidman.errors import InvalidInput, MissingInput


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Write a directory as ``path.tmp`` and move it into place only when the block succeeds.

    The old directory is renamed aside to ``path.old`` before the new one is renamed in, and deleted
    after, so a kill at any moment leaves ``path`` or ``path.old`` complete (never only ``.tmp``);
    the next write puts a stranded ``path.old`` back first.
    """
    path = Path(path)
    tmp, old = path.with_name(path.name + ".tmp"), path.with_name(path.name + ".old")
    if old.exists():  # a kill between the two renames of a previous write
        if path.exists():
            shutil.rmtree(old)
        else:
            os.replace(old, path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    yield tmp
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)


def _private_tmp(path: Path) -> Path:
    """A temporary name beside ``path`` that is this writer's own (process and thread), so concurrent
    writers of one file never write into or rename away each other's temporary file."""
    return path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")


@contextmanager
def atomic_file(path: str | Path, fsync: bool = False) -> Iterator[Path]:
    """Write a file through a temporary path and rename it into place only when the block succeeds.

    ``with atomic_file(out) as tmp: writer(tmp)``: a crash or an exception mid-write leaves the old
    ``path`` (or none) untouched, never a half-written one; the temporary file is removed on an
    exception. ``fsync`` flushes the data to disk before the rename (files other programs read)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _private_tmp(path)
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # only left when the block failed


def atomic_write_bytes(path: str | Path, data: bytes, fsync: bool = False) -> None:
    """``data`` written to ``path`` atomically (see ``atomic_file``)."""
    with atomic_file(path, fsync) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str, fsync: bool = False) -> None:
    """``text`` written to ``path`` atomically (see ``atomic_file``)."""
    atomic_write_bytes(path, text.encode(), fsync)


def save_json(path: str | Path, obj) -> None:
    """Atomic JSON write (``atomic_write_text``). The temporary name is the writer's own (process
    and thread), so concurrent writers of one file each rename a complete file: the last one wins."""
    atomic_write_text(path, json.dumps(obj, indent=2, default=str))


def read_model_config(directory: str | Path, fmt: str | tuple[str, ...], what: str) -> dict:
    """``directory/config.json`` of a saved model, checked to be of format ``fmt`` (or one of them: the
    current layout first, then the older ones its reader migrates)."""
    cfg_file = Path(directory) / "config.json"
    if not cfg_file.exists():
        raise MissingInput(f"{cfg_file}: not a {what} directory (no config.json)")
    try:
        meta = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as e:
        raise InvalidInput(f"{cfg_file}: not valid JSON ({e})") from None
    formats = (fmt,) if isinstance(fmt, str) else tuple(fmt)
    if meta.get("format") not in formats:
        older = f" (or the older {', '.join(map(repr, formats[1:]))})" if formats[1:] else ""
        raise InvalidInput(f"{cfg_file}: format {meta.get('format')!r} is not {formats[0]!r}{older} (a {what})")
    return meta


def read_json(path: str | Path) -> dict:
    """A JSON object from ``path``; a missing, unreadable or malformed file raises ValueError naming it."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InvalidInput(f"{path}: cannot read JSON ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise InvalidInput(f"{path}: expected a JSON object, got {type(obj).__name__}")
    return obj


def load_safetensors(path: str | Path, device: str = "cpu") -> dict:
    """``safetensors.torch.load_file`` whose errors name the file (a truncated or corrupt file, or none)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"{path}: no such weights file")
    try:
        return load_file(str(path), device=device)
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise InvalidInput(f"{path}: not a readable safetensors file (truncated or corrupt?): {type(e).__name__}: {e}") from None
