"""benchmarks/collect_repro.py: the layers of a collection compared across process conditions."""
import os

import pytest

from tests.helpers.benchmarks import load_benchmark


def test_compare_names_the_layer_and_counts_the_frames_that_differ():
    mod = load_benchmark("collect_repro")
    ref = [{"simulation": "a", "renderer/corner": ["f0", "f1", "f2"], "encoder/corner": "v"}] * 2
    got = [ref[0], {"simulation": "a", "renderer/corner": ["f0", "XX", "f2"], "encoder/corner": "w"}]
    assert mod.compare(ref, ref) == {layer: "identical" for layer in mod.LAYERS}
    assert mod.compare(ref, got) == {"simulation": "identical", "renderer": "1 of 2 episodes (1 of 6 frames) differ",
                                     "encoder": "1 of 2 episodes differ"}


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pins a process to one of several CPUs")
def test_a_process_pinned_to_one_cpu_collects_the_same_bytes(capsys):
    res = load_benchmark("collect_repro").main(["--episodes", "1", "--size", "32", "--max-steps", "15",
                                                "--variants", "one-cpu"])
    assert res["identical"] and res["table"] == {"one-cpu": {layer: "identical" for layer in ("simulation", "renderer",
                                                                                               "encoder")}}
    assert len(res["hashes"]["plain"][0]["renderer/gripperPOV"]) == 15
    assert "reproduce: python" in capsys.readouterr().out
