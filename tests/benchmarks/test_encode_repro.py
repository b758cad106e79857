"""benchmarks/encode_repro.py: the same frames encoded again and again, after the heap was dirtied."""
import numpy as np

from tests.helpers.benchmarks import load_benchmark


def test_each_setting_is_encoded_and_compared_with_sse42(tmp_path, capsys):
    mod = load_benchmark("encode_repro")
    frames = np.random.default_rng(0).integers(0, 256, (12, 32, 32, 3), dtype=np.uint8)
    from vidman.data.video import encode_frames
    encode_frames(tmp_path / "in.mp4", frames, fps=10)
    out = tmp_path / "res.json"
    rc = mod.main(["--video", str(tmp_path / "in.mp4"), "--encodes", "3", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "x264's choice" in text and "asm=SSE4.2" in text and "reproduce: python" in text
    import json
    res = json.loads(out.read_text())
    assert res["shape"] == [12, 32, 32, 3] and set(res["results"]) == {"x264's choice", "vidman", "asm=SSE4.2"}
    assert all(r["encodes"] == 3 and r["distinct"] >= 1 for r in res["results"].values())


def test_svt_av1_is_a_setting_of_its_own(tmp_path, capsys):
    mod = load_benchmark("encode_repro")
    from vidman.data.video import encode_frames
    encode_frames(tmp_path / "in.mp4", np.random.default_rng(1).integers(0, 256, (6, 32, 32, 3), dtype=np.uint8), fps=10)
    assert mod.main(["--video", str(tmp_path / "in.mp4"), "--encodes", "2", "--settings", "svt-av1"]) == 0
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("svt-av1")]
    assert len(row) == 1 and " av1 " in row[0] and "of 2" in row[0], row


def test_an_unknown_setting_is_named():
    import pytest
    with pytest.raises(SystemExit):
        load_benchmark("encode_repro").main(["--settings", "vidman,avx9"])
