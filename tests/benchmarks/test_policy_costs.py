"""benchmarks/policy_costs.py, vidman's half (no lerobot needed): VidMan's stage-2 step and image BC's
step, timed in alternating rounds on a tiny collected dataset, with their chunks, table and record."""
import json

import pytest

from tests.helpers.benchmarks import load_benchmark
from tests.helpers.lerobot_fixtures import write_tiny_dataset


def _module():
    return load_benchmark("policy_costs")


def test_vidman_and_bc_rows_are_timed_in_alternating_rounds(tmp_path):
    from vidman.models.vae import FrameTokenizer, VAEConfig

    data = write_tiny_dataset(tmp_path / "ds")
    vae = tmp_path / "vae"
    FrameTokenizer.from_config(VAEConfig(image_size=64, block_out_channels=(8, 8, 8, 8), norm_num_groups=4)).save_pretrained(vae)
    out = tmp_path / "costs.json"
    rec = _module().main([str(data), "--policies", "vidman,bc", "--vae", str(vae), "--rounds", "2", "--steps", "2",
                          "--warmup", "1", "--chunks", "2", "--batch-size", "4", "--in-process", "--json", str(out),
                          "--load", "a test"])
    assert json.loads(out.read_text()) == json.loads(json.dumps(rec))  # the record, written and read back
    assert [list(r) for r in rec["rounds"]] == [["vidman", "bc"], ["vidman", "bc"]]
    for name in ("vidman", "bc"):
        row = rec["rows"][name]
        assert len(row["steps"]) == 4 and all(s > 0 for s in row["steps"])  # 2 rounds x 2 timed steps
        assert len(row["chunks"]["default"]) == 4 and row["chunk_s"]["default"] > 0
        assert row["batch_size"] == 4 and row["sample_s"] == pytest.approx(row["step_s"] / 4) and row["params"] > 0
    assert rec["rows"]["vidman"]["step_x_vidman"] == 1.0
    assert rec["rows"]["bc"]["chunk_x_vidman"]["default"] == pytest.approx(
        rec["rows"]["bc"]["chunk_s"]["default"] / rec["rows"]["vidman"]["chunk_s"]["default"])
    assert rec["threads"] == 1 and rec["load"] == "a test" and rec["commit"] and "--rounds 2" in rec["command"]
    table = _module().markdown(rec["rows"])
    assert "| VidMan tiny stage 2 |" in table and "| vidman image BC |" in table and "(1.0x)" in table


def test_step_seconds_needs_a_row_for_every_step(tmp_path):
    rows = [{"step": s, "time": 0.5 * s} for s in (1, 2, 3)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert _module().step_seconds(tmp_path / "metrics.jsonl") == pytest.approx([0.5, 0.5, 0.5])
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"step": 10, "time": 1.0}) + "\n")
    with pytest.raises(ValueError, match="every step"):
        _module().step_seconds(tmp_path / "metrics.jsonl")


def test_lerobot_episodes_hold_out_every_fifth_of_each_task(tmp_path):
    data = write_tiny_dataset(tmp_path / "ds", lengths=(5,) * 12)  # tasks a, b, a, a, b, a, ...: 8 of a, 4 of b
    # a's episodes are 0, 2, 3, 5, 6, 8, 9, 11 (its 5th: 6), b's 1, 4, 7, 10 (no 5th): as run.sh chooses
    assert _module().train_episodes(data) == [e for e in range(12) if e != 6]


def test_preloaded_allocator_rows_are_keyed_and_compared_with_the_system_allocator():
    m = _module()
    env = m.preload_env({"LD_PRELOAD": "libother.so", "PATH": "/bin"}, "/usr/lib/libjemalloc.so.2")
    assert env["LD_PRELOAD"] == "/usr/lib/libjemalloc.so.2 libother.so" and env["MALLOC_CONF"] == m.JEMALLOC_CONF
    assert m.preload_env({"MALLOC_CONF": "narenas:1"}, "/x/libjemalloc.so.2")["MALLOC_CONF"] == "narenas:1"  # the user's wins
    assert "MALLOC_CONF" not in m.preload_env({}, "/x/libtcmalloc_minimal.so.4")
    assert m.row_name("diffusion", None) == "diffusion" and m.row_name("diffusion", "/x/libjemalloc.so.2") == "diffusion+libjemalloc.so.2"

    def res(step, chunk, faults=None):
        return {"step_s": [step, step], "chunk_s": {"default": [chunk]}, "params": 10, "batch_size": 8,
                **({"faults": [faults, faults]} if faults is not None else {})}
    rounds = [{"act": res(4.0, 0.2, 900_000), "act+libjemalloc.so.2": res(2.0, 0.1, 300),
               "vidman": res(1.0, 0.05), "vidman+libjemalloc.so.2": res(1.0, 0.05)}] * 2
    rows = m.summarise(rounds)
    assert list(rows) == ["act", "act+libjemalloc.so.2", "vidman", "vidman+libjemalloc.so.2"]
    assert rows["act+libjemalloc.so.2"]["x_system"] == {"step": 0.5, "chunk": {"default": 0.5}}
    assert "x_system" not in rows["act"] and rows["act"]["step_x_vidman"] == 4.0 and rows["act"]["faults"] == 900_000
    table = m.markdown(rows)
    assert "| LeRobot `act`, libjemalloc.so.2 |" in table and "page faults a step |" in table and "900,000 |" in table
    assert table.splitlines()[3].endswith("| 300 | 0.50x / 0.50x |") and table.splitlines()[2].endswith("| 900,000 | |")


@pytest.mark.parametrize("extra, message", [(["--preload", "/nonexistent/libjemalloc.so.2"], "no such file"),
                                            (["--preload", __file__, "--in-process"], "worker processes")])
def test_preload_errors_name_the_argument(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit):
        _module().main([str(tmp_path), "--policies", "bc", *extra])
    err = capsys.readouterr().err
    assert "--preload" in err and message in err
