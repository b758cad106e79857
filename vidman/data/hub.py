"""Datasets named by a Hugging Face hub id (``org/name`` or ``org/name@revision``), resolved to a local
snapshot through ``huggingface_hub`` and its standard cache (``HF_HUB_CACHE``, default ``~/.cache/huggingface/hub``).

A local directory always wins over a hub id of the same spelling. The snapshot directory holds its
commit hash (``.../snapshots/<sha>``), so a run that records its resolved data path records the
revision it trained on; ``@revision`` pins one (a tag, branch or commit).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from vidman.errors import MissingInput

HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+(@[\w./-]+)?$")


def hub_cache() -> Path:
    """Where huggingface_hub keeps snapshots (read at call time, so tests can point it elsewhere)."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"])
    return Path(os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface")) / "hub"


def resolve_dataset(spec: str) -> Path:
    """A local dataset directory for ``spec``: the path itself, or the hub snapshot of a dataset id."""
    path = Path(spec)
    if path.suffix == ".jsonl" and not path.exists():  # a video index (data.video_folder), never a hub id
        raise MissingInput(f"{spec}: no such video index file")
    if path.exists() or not HUB_ID.match(spec):
        if not path.exists():
            raise MissingInput(f"{spec}: no such dataset directory (nor a hub id such as lerobot/pusht[@rev])")
        return path
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    repo, _, revision = spec.partition("@")
    offline = os.environ.get("HF_HUB_OFFLINE", "0").lower() in ("1", "true", "yes", "on")
    cache = hub_cache()
    try:
        return Path(snapshot_download(repo, repo_type="dataset", revision=revision or None, cache_dir=cache,
                                      local_files_only=offline))
    except LocalEntryNotFoundError:
        how = "HF_HUB_OFFLINE is set" if offline else "the hub is unreachable or has no such dataset"
        raise MissingInput(
            f"{spec}: no such local directory, and not in the local hub cache {cache} while {how}; on a machine with network run "
            f"`huggingface-cli download --repo-type dataset {repo}{' --revision ' + revision if revision else ''}` "
            f"with HF_HUB_CACHE={cache} (or copy the dataset directory here and pass its path)") from None
    except HfHubHTTPError as e:  # no such repo or revision, gated, ...: one line, not a traceback
        raise MissingInput(f"{spec}: no such local directory, and the hub refused it: "
                                f"{type(e).__name__}: {str(e).splitlines()[0]}") from None


__all__ = ["resolve_dataset", "hub_cache"]
