"""Shared fixtures for tests/data: ``tiny_dataset`` (a tiny v3.0 dataset written by LeRobotWriter)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.lerobot_fixtures import write_tiny_dataset


@pytest.fixture
def tiny_dataset(tmp_path: Path) -> Path:
    """Root of a finished v3.0 dataset: 3 episodes (20/17/23 frames), 32x32 "corner" + "gripperPOV"
    videos (H.264), observation.state (4,), action (4,), fps 10, 2 tasks."""
    return write_tiny_dataset(tmp_path / "tiny")
