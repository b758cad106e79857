"""What pip sees: the version ranges vidman declares (each end tested by an environment of
scripts/setup_env.sh) and the LeRobot plugin's distribution layout."""

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet

ROOT = Path(__file__).resolve().parents[1]


def _project(path: Path) -> dict:
    return tomllib.loads(path.read_text())["project"]


def _spec(name: str) -> SpecifierSet:
    reqs = [Requirement(r) for r in _project(ROOT / "pyproject.toml")["dependencies"]]
    return next(r.specifier for r in reqs if r.name == name)


def test_declared_ranges_admit_lerobot_and_the_tested_versions():
    assert all(v in SpecifierSet(_project(ROOT / "pyproject.toml")["requires-python"]) for v in ("3.11.7", "3.12.1", "3.13.0"))
    torch = _spec("torch")
    # the default wheel, lerobot 0.7.1's environment, the lower-bound one (0.6.1 needs < 2.12), the Python 3.13 one
    assert all(v in torch for v in ("2.13.0", "2.14.1", "2.7.1", "2.11.0", "2.15.0")) and "2.16.0" not in torch
    assert "0.39.0" in _spec("diffusers") and "0.38.0" in _spec("diffusers")  # lerobot[diffusion]: >=0.38,<0.40
    assert "5.22.2" in _spec("transformers")  # lerobot[smolvla,pi,libero]: >=5.22,<5.23
    assert "3.0.0" in _spec("metaworld") and "3.1.1" in _spec("metaworld")  # lerobot[metaworld]: ==3.0.0
    assert "15.1.0" in _spec("av")  # lerobot[dataset]: < 16
    assert "4.2.0" not in _spec("mujoco")  # MuJoCo 4 breaks metaworld 3.0.0


def test_the_plugin_is_a_distribution_lerobot_finds_and_nothing_shadows_it():
    plugin = _project(ROOT / "lerobot_plugin" / "pyproject.toml")
    assert plugin["name"] == "lerobot_policy_vidman"  # LeRobot imports distributions named lerobot_policy_*
    assert (ROOT / "lerobot_plugin" / "lerobot_policy_vidman" / "__init__.py").is_file()
    # a folder of the package's name at the root would be imported (as an empty namespace package) from there
    assert not (ROOT / "lerobot_policy_vidman").exists()
