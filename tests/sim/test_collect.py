"""Scripted-expert collection: round trip through the LeRobot files, bookkeeping, resume."""

import json

import numpy as np
import pytest

import vidman.sim.collect as collect
from vidman.sim.collect import CollectConfig, COLLECTION_FILE, collect_metaworld, expert_episode
from vidman.sim.metaworld import INSTRUCTIONS, close_cached_env

TASK, SIZE, STEPS = "reach-v3", 32, 150
ARGS = dict(tasks=TASK, episodes_per_task=2, cameras=("corner",), size=SIZE, seed=0, workers=1,
            max_steps=STEPS, n_eval_configs=5)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("mw") / "ds"
    summary = collect_metaworld(CollectConfig(**ARGS), out, progress=False)
    return out, summary


def test_collection_reads_back_the_rendered_episodes(dataset):
    from vidman.data.lerobot import LeRobotMeta, decode_video, read_columns

    out, summary = dataset
    assert summary["episodes"] == 2 and summary["frames_per_second"] > 0 and summary["seconds"] > 0
    meta = json.loads((out / COLLECTION_FILE).read_text())
    assert meta["complete"] and meta["tasks"] == [TASK] and meta["instructions"][TASK] == INSTRUCTIONS[TASK]
    eps = meta["episodes"]
    assert [e["episode_index"] for e in eps] == [0, 1] and all(e["success"] for e in eps)
    train = {(e["config_seed"], e["config_index"]) for e in eps}
    held_out = {tuple(c) for c in meta["eval_configs"][TASK]}
    assert len(held_out) == 5 and not train & held_out

    lr = LeRobotMeta.load(out)
    cols = read_columns(lr, ["action", "observation.state", "episode_index", "frame_index"])
    video = decode_video(lr, "observation.images.corner")
    assert video.shape == (sum(e["length"] for e in eps), SIZE, SIZE, 3)
    for e in eps:
        ref = expert_episode(TASK, (e["config_seed"], e["config_index"]), ("corner",), SIZE, STEPS)
        assert ref["success"] and ref["length"] == e["length"]
        assert e["frames_sha256"] == ref["frames_sha256"] == {  # the raw frames' digest, re-rendered alike
            "corner": collect.frames_digest(ref["data"]["observation.images.corner"])}
        sel = cols["episode_index"] == e["episode_index"]
        np.testing.assert_array_equal(cols["frame_index"][sel], np.arange(e["length"]))
        np.testing.assert_array_equal(cols["action"][sel], ref["data"]["action"])  # exact, clipped
        np.testing.assert_array_equal(cols["observation.state"][sel], ref["data"]["observation.state"])
        assert np.abs(cols["action"][sel]).max() <= 1.0
        frames, rendered = video[sel].astype(np.float64), ref["data"]["observation.images.corner"]
        psnr = 10 * np.log10(255**2 / ((frames - rendered) ** 2).mean())
        assert psnr > 25, f"decoded frames differ from the rendered ones: PSNR {psnr:.1f} dB"  # H.264 at 32 px

        def err(a, b):
            return np.abs(a - b.astype(np.float64)).mean()

        # in step: the first/last decoded frames match the first/last rendered ones, not the other end
        assert err(frames[0], rendered[0]) < err(frames[0], rendered[-1])
        assert err(frames[-1], rendered[-1]) < err(frames[-1], rendered[0])
    close_cached_env()


def test_finished_output_is_refused(dataset):
    out, _ = dataset
    with pytest.raises(FileExistsError, match="finished"):
        collect_metaworld(CollectConfig(**ARGS), out, progress=False)


def test_interrupted_collection_resumes_to_the_same_dataset(dataset, tmp_path, monkeypatch):
    from vidman.data.lerobot import LeRobotMeta, read_columns

    out = tmp_path / "ds"
    real, calls = collect.expert_episode, []

    def dies_on_second(*a, **k):
        calls.append(a)
        if len(calls) == 2:
            raise KeyboardInterrupt("simulated interruption")
        return real(*a, **k)

    monkeypatch.setattr(collect, "expert_episode", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        collect_metaworld(CollectConfig(**ARGS), out, progress=False)
    partial = json.loads((out / COLLECTION_FILE).read_text())
    assert not partial["complete"] and len(partial["episodes"]) == 1
    with pytest.raises(ValueError, match="incomplete"):
        LeRobotMeta.load(out)  # recognisably unfinished
    with pytest.raises(ValueError, match="episodes_per_task"):
        collect_metaworld(CollectConfig(**{**ARGS, "episodes_per_task": 3}), out, progress=False)  # resume must not change settings

    monkeypatch.setattr(collect, "expert_episode", real)
    summary = collect_metaworld(CollectConfig(**ARGS), out, progress=False)
    assert summary["episodes"] == 2 and summary["attempts"] == 1  # only the missing episode was rerun
    resumed = json.loads((out / COLLECTION_FILE).read_text())
    full = json.loads((dataset[0] / COLLECTION_FILE).read_text())
    assert resumed["episodes"] == full["episodes"] and resumed["attempts"] == full["attempts"]
    a = read_columns(out, ["action", "observation.state"])
    b = read_columns(dataset[0], ["action", "observation.state"])
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    close_cached_env()


def test_bad_arguments_name_the_value(tmp_path):
    with pytest.raises(ValueError, match="frontview"):
        collect_metaworld(CollectConfig(**{**ARGS, "cameras": ("frontview",)}), tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="pick-plce-v3"):
        collect_metaworld(CollectConfig(**{**ARGS, "tasks": "pick-plce-v3"}), tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="33"):
        collect_metaworld(CollectConfig(**{**ARGS, "size": 33}), tmp_path / "x", progress=False)


@pytest.mark.slow
def test_two_workers_write_the_same_dataset(dataset, tmp_path):
    from vidman.data.lerobot import read_columns

    summary = collect_metaworld(CollectConfig(**{**ARGS, "workers": 2}), tmp_path / "ds2", progress=False)
    assert summary["episodes"] == 2
    a = json.loads((tmp_path / "ds2" / COLLECTION_FILE).read_text())
    b = json.loads((dataset[0] / COLLECTION_FILE).read_text())
    assert a["episodes"] == b["episodes"] and a["attempts"] == b["attempts"]
    x, y = read_columns(tmp_path / "ds2", ["action"]), read_columns(dataset[0], ["action"])
    np.testing.assert_array_equal(x["action"], y["action"])


_COLLECT_IN_A_CHILD = """
import json, os, sys
cpus = sorted(os.sched_getaffinity(0))
os.sched_setaffinity(0, cpus[:1])  # one CPU: what libx264 sizes its thread pool by when left to choose
from vidman.sim.collect import CollectConfig, collect_metaworld
args = json.loads(sys.argv[1])
collect_metaworld(CollectConfig(**{**args, "cameras": tuple(args["cameras"])}), sys.argv[2], progress=False)
print(len(cpus))
"""


@pytest.mark.slow
def test_two_collections_with_the_same_seed_are_bit_identical(tmp_path):
    """The second collection runs in another process, on one CPU and with another hash seed: every file
    is byte-identical (videos, parquets, stats), and the collection record differs only in its summary's
    output path and timing. Before the encoder's thread count was fixed, every decoded frame of these
    128 px videos differed (x264 caps its threads on smaller frames, so 32 and 64 px never showed it)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from vidman.data.lerobot import LeRobotMeta, decode_video

    args = {**ARGS, "cameras": ["corner", "gripperPOV"], "size": 128}
    a, b = tmp_path / "a", tmp_path / "b"
    collect_metaworld(CollectConfig(**{**args, "cameras": tuple(args["cameras"])}), a, progress=False)
    close_cached_env()
    repo = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONHASHSEED": "12345", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([repo, os.environ.get("PYTHONPATH", "")])}
    child = subprocess.run([sys.executable, "-c", _COLLECT_IN_A_CHILD, json.dumps(args), str(b)], env=env,
                           capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr[-3000:]
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    record = Path(COLLECTION_FILE)
    differ = [f for f in files if f != record and (a / f).read_bytes() != (b / f).read_bytes()]
    assert not differ, f"files that differ between two collections: {differ}"
    ra, rb = (json.loads((d / record).read_text()) for d in (a, b))
    assert {k: v for k, v in ra.items() if k != "summary"} == {k: v for k, v in rb.items() if k != "summary"}
    ma, mb = LeRobotMeta.load(a), LeRobotMeta.load(b)
    for key in ma.video_keys:  # the decoded frames, what training sees
        np.testing.assert_array_equal(decode_video(ma, key), decode_video(mb, key))


def _packets(path) -> list[bytes]:
    """A video's H.264 packets in decode order, as bytes (the encoder's output, below the container)."""
    import av

    with av.open(str(path)) as c:
        return [bytes(p) for p in c.demux(c.streams.video[0]) if p.size]


def test_a_video_only_collection_keeps_the_frames_and_no_actions(dataset, tmp_path):
    """`collect metaworld --video-only`: a real expert episode, its frames alone; stage 1's reader takes it."""
    import torch

    from vidman.data.latents import encode_datasets
    from vidman.data.lerobot import DatasetError, LeRobotMeta, decode_video, read_columns

    out = tmp_path / "videos"
    summary = collect_metaworld(CollectConfig(**{**ARGS, "episodes_per_task": 1, "video_only": True}), out, progress=False)
    close_cached_env()
    meta, record = LeRobotMeta.load(out), json.loads((out / COLLECTION_FILE).read_text())
    assert summary["episodes"] == 1 and record["video_only"] is True
    assert "action" not in meta.features and "observation.state" not in meta.features
    with pytest.raises(DatasetError, match="'action'"):
        read_columns(meta, ["action"])
    full = json.loads((dataset[0] / COLLECTION_FILE).read_text())
    # the same configuration and length as with actions, and the same raw frames (their digests) ...
    assert record["episodes"][0] == full["episodes"][0], "the renderer (or the expert) gave other frames"
    # ... the same H.264 packets (the encoder is deterministic) ...
    key, n = "observation.images.corner", record["episodes"][0]["length"]
    full_meta = LeRobotMeta.load(dataset[0])
    pa, pb = _packets(meta.video_file(0, key))[:n], _packets(full_meta.video_file(0, key))[:n]
    assert pa == pb, ("the same raw frames encoded to other H.264 packets (the encoder's difference); packets that "
                      f"differ: {[i for i in range(n) if pa[i] != pb[i]]}")
    # ... and the same decoded frames, bit for bit
    a, b = decode_video(meta, key), decode_video(full_meta, key, episodes=[0])
    assert np.array_equal(a, b), ("the same packets decoded to other frames (the decoder's difference); frames that "
                                  f"differ: {[i for i in range(len(a)) if not np.array_equal(a[i], b[i])]}")

    class Text:  # the latent cache takes any text encoder and tokenizer with these methods
        def encode(self, texts):
            return torch.ones(len(texts), 1, 8), torch.ones(len(texts), 1, dtype=torch.bool)

    class Pool:
        identity = "mean-pool-4"

        def encode(self, x):  # (N, 3, 16, 16) -> (N, 3, 4, 4)
            return torch.nn.functional.avg_pool2d(x, 4)

    tok = Pool()
    data = encode_datasets([str(out)], ("corner",), tok, Text(), 16, with_actions=False)
    assert data.latents["corner"].shape[0] == record["episodes"][0]["length"] and data.action is None
    with pytest.raises(ValueError, match="'action'"):
        encode_datasets([str(out)], ("corner",), tok, Text(), 16, with_actions=True)  # not a stage-2 dataset
