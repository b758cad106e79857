"""Tracked files re-run on any machine: no absolute paths of the machine they were written on, and no
script that finds or stops processes by name (which can stop another user's jobs).

A machine path is a home, work, root or tmp directory at the start of a path (``/home/...``,
``/work/...``, ``/tmp/...``, ``/Users/...``, ``C:\\Users\\...``). The same words inside a relative or
longer path (``../work/x``, ``docs/home/x``, ``https://host/tmp/x``, ``~/work``, ``$HOME/tmp``) are
not one. Test modules under tests/ may hold literal paths where a test needs them (``test_*.py``,
``conftest.py``); any other tracked file, under tests/ too, may not.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A root directory of a machine, not preceded by anything that makes it part of a longer or relative
# path: a word character, '.', '~', '$', '}', '-' or another '/' (a URL's host, ``a/b``).
MACHINE_PATH = re.compile(r"(?<![\w.~$}/-])/(?:home|work|root|tmp|Users)/|file://(?:/[\w.-]+)*/(?:home|work|root|tmp)/"
                          r"|\b[A-Z]:\\Users\\")
# Finding or stopping processes by name. Spelled with classes so this file does not match itself.
BY_NAME = re.compile(r"\bp[k]ill\b|\bkill[a]ll\b|\bp[g]rep\s+-[a-zA-Z]*f")


def tracked_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [ROOT / p for p in out.decode().split("\0") if p and (ROOT / p).is_file()]


def text(path: Path) -> str | None:
    data = path.read_bytes()
    if b"\0" in data[:8192]:
        return None  # binary (images, archives)
    return data.decode("utf-8", errors="replace")


def a_test_module(rel: str) -> bool:
    name = rel.rsplit("/", 1)[-1]
    return rel.startswith("tests/") and (name.startswith("test_") or name == "conftest.py")


def hits(pattern: re.Pattern, skip) -> list[str]:
    found = []
    for path in tracked_files():
        rel = path.relative_to(ROOT).as_posix()
        if skip(rel) or (body := text(path)) is None:
            continue
        for n, line in enumerate(body.splitlines(), 1):
            if pattern.search(line):
                found.append(f"{rel}:{n}: {line.strip()[:160]}")
    return found


def test_no_tracked_file_names_a_machine_path():
    found = hits(MACHINE_PATH, a_test_module)
    assert not found, ("absolute machine paths; name inputs relative to the repository or take them as "
                       "arguments, and results relative to their output directory:\n" + "\n".join(found))


def test_no_tracked_file_finds_or_stops_processes_by_name():
    found = hits(BY_NAME, lambda rel: rel == "tests/test_repo_hygiene.py")
    assert not found, ("processes found or stopped by name; wait on (or signal) the process ids the script "
                       "started itself:\n" + "\n".join(found))


@pytest.mark.parametrize("line", [
    "PY=/work/main/.venv/bin/python", 'Path("/tmp/abl_cpu")', "cd /home/user/exp", "--out /root/runs",
    '"/work/exp/s1v/vidman-s1v8"', "see file:///tmp/report.html", r"C:\Users\me\vidman", "/Users/me/vidman",
    "(/tmp/x)", "A=/work/x:/work/y",
])
def test_a_machine_path_is_found(line):
    assert MACHINE_PATH.search(line)


@pytest.mark.parametrize("line", [
    "../work/vidman", "docs/home/page.md", "https://example.com/tmp/x", "~/work/vidman", "$HOME/tmp/x",
    "${TMPDIR}/tmp/x", "runs/tmp/seed0", "git grep -nE '/(work|root|home|tmp)/'", "tmp_path / 'work'",
    "network/home/", "a-/tmp/",
])
def test_a_relative_path_or_url_is_not(line):
    assert not MACHINE_PATH.search(line)


@pytest.mark.parametrize("line, found", [
    ('p' 'kill -f "ablate --out low"', True), ("kill" "all python", True), ("while p" 'grep -f "x"; do', True),
    ('a=$(p' 'grep -fc "vidman")', True), ("p" "grep -af name", True), ("pgrep -u me", False),
    ('kill "$pid"; wait "$pid"', False), ("sk" "ill" "all", False),
])
def test_process_name_matching_is_found(line, found):
    assert bool(BY_NAME.search(line)) is found
