"""Hub dataset ids resolve through huggingface_hub's standard cache; offline, a missing one fails in one line."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from vidman.data.hub import resolve_dataset
from vidman.data.lerobot import LeRobotMeta

FIXTURE = Path(__file__).parents[1] / "fixtures" / "lerobot" / "v30_image_wrist"
SHA = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def hub(tmp_path, monkeypatch):
    """A pre-populated hub cache, laid out as huggingface_hub writes it, holding vidman/v30_image_wrist."""
    repo = tmp_path / "hub" / "datasets--vidman--v30_image_wrist"
    shutil.copytree(FIXTURE, repo / "snapshots" / SHA)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(SHA)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return tmp_path / "hub"


def test_hub_id_resolves_to_the_cached_snapshot(hub, tmp_path, monkeypatch):
    root = resolve_dataset("vidman/v30_image_wrist")
    assert root == hub / "datasets--vidman--v30_image_wrist" / "snapshots" / SHA  # the path pins the revision
    assert resolve_dataset(f"vidman/v30_image_wrist@{SHA}") == root
    assert LeRobotMeta.load(root).total_frames == 46
    monkeypatch.chdir(tmp_path)
    local = Path(shutil.copytree(FIXTURE, tmp_path / "vidman" / "v30_image_wrist"))
    assert resolve_dataset("vidman/v30_image_wrist").resolve() == local  # a local directory wins


def test_offline_missing_dataset_says_where_a_copy_goes(hub):
    with pytest.raises(FileNotFoundError, match=r"vidman/other: no such local directory, and not in the local hub cache "
                                                r".*hub while HF_HUB_OFFLINE is set; on a machine with network run `huggingface-cli download "
                                                r"--repo-type dataset vidman/other` with HF_HUB_CACHE="):
        resolve_dataset("vidman/other")
    with pytest.raises(FileNotFoundError, match=r"no_such/dir/here: no such dataset directory"):
        resolve_dataset("no_such/dir/here")


def test_cli_takes_hub_ids_and_weights(hub, tmp_path, capsys):
    from vidman.cli import main
    from vidman.data.spec import DataSpec

    assert main(["dataset", "info", "vidman/v30_image_wrist"]) == 0
    assert "frames 46" in capsys.readouterr().out
    other = shutil.copytree(FIXTURE, tmp_path / "local")
    spec = DataSpec.parse(["vidman/v30_image_wrist:0.7", f"{other}:0.3"])
    assert spec.roots[0].endswith(SHA) and spec.roots[1] == str(other) and spec.weights == [0.7, 0.3]
    assert spec.specs == ["vidman/v30_image_wrist", str(other)]
    plain = DataSpec.parse([str(other)])
    assert (plain.roots, plain.weights, plain.camera_maps, plain.grippers) == ([str(other)], None, None, None)
    with pytest.raises(ValueError, match="give a weight to every dataset or to none"):
        DataSpec.parse(["vidman/v30_image_wrist:0.7", str(other)])
    with pytest.raises(ValueError, match="weights are for pretrain and finetune; eval takes plain datasets"):
        spec.plain("eval")


def test_train_vae_keeps_a_hub_datasets_vae_out_of_the_hub_cache(hub, tmp_path, monkeypatch):
    from vidman.cli import _vae_home

    monkeypatch.setenv("VIDMAN_CACHE", str(tmp_path / "vc"))
    root = str(resolve_dataset("vidman/v30_image_wrist"))
    assert _vae_home("vidman/v30_image_wrist@main", root) == tmp_path / "vc" / "vae" / "vidman--v30_image_wrist"
    local = shutil.copytree(FIXTURE, tmp_path / "local")
    assert _vae_home(str(local), str(local)) == local / "vae"
