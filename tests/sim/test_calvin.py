"""CALVIN's evaluation chains and start states (vidman/sim/calvin.py) against CALVIN's own code.

The digests were made by running mees/calvin fa03f01's ``get_sequences(1000)`` and
``get_env_state_for_initial_condition`` (Python 3.8, numpy 1.24.4, pyhash 0.9.3) and hashing the
canonical JSON of the chains with their start conditions, and of every scene_obs rounded to 6 decimals.
``get_sequences(20)`` (2 s here) runs in the default suite; the 1000 chains (about 90 s on this shared
2-core machine: 7M rejected draws) are the slow test.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from vidman.sim import calvin

CALVIN_20_CHAINS_SHA256 = "891213cb6f09862420a930945ec5aacccd42ccb2e5c8096ebb8ed672ce3cc247"
CALVIN_CHAINS_SHA256 = "604957a8a2d3102941b278df07df4950bc41f340ed959077b20467d5f692318a"
CALVIN_SCENES_SHA256 = "6a0c3c5b136f37cc89d7e2eacc2c0cd3dc3f27a0e9709853ead719aafb04c4d9"
FIRST_SCENE = [0.28, 0.22, 0.0, 0.088, 1.0, 1.0, -0.240851662, 0.0924044687, 0.460990009, 0.0, 0.0, 1.8859410064104645,
               0.229995412, -0.11999514, 0.45999001, 0.0, 0.0, 1.488143437705632, 0.070341633, 0.0924044687,
               0.460990009, 0.0, 0.0, 1.4683986863194542]


def _digest(chains) -> str:
    return hashlib.sha256(json.dumps([[s, list(c)] for s, c in chains], separators=(",", ":")).encode()).hexdigest()


def test_the_first_20_chains_are_calvins():
    chains = calvin.chain_sequences(20)
    assert _digest(chains) == CALVIN_20_CHAINS_SHA256
    assert chains[0][1] == ("close_drawer", "move_slider_left", "rotate_pink_block_left", "turn_on_led", "lift_red_block_slider")
    for state, chain in chains:
        assert calvin.valid_chain(state, chain) and len(set(chain)) == 5


@pytest.fixture(scope="module")
def chains():
    return calvin.chain_sequences(1000)


@pytest.mark.slow
def test_the_1000_chains_are_calvins(chains):
    assert len(chains) == 1000 and len(calvin.initial_conditions()) == 192
    assert _digest(chains) == CALVIN_CHAINS_SHA256
    assert chains[0][1] == ("rotate_blue_block_right", "move_slider_right", "lift_red_block_slider", "place_in_slider",
                            "turn_off_lightbulb")
    for state, chain in chains[:50]:
        assert calvin.valid_chain(state, chain) and len(set(chain)) == 5


@pytest.mark.slow
def test_the_start_states_are_calvins(chains):
    scenes = json.dumps([[round(float(x), 6) for x in calvin.initial_state(s)[1]] for s, _ in chains], separators=(",", ":"))
    assert hashlib.sha256(scenes.encode()).hexdigest() == CALVIN_SCENES_SHA256


def test_the_first_chains_start_state_is_calvins():
    first = {"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "slider_left",
             "blue_block": "table", "pink_block": "slider_right", "grasped": 0}  # get_sequences(1000)[0]
    robot, scene = calvin.initial_state(first)
    assert np.array_equal(scene, FIRST_SCENE) and np.array_equal(robot, calvin.ROBOT_OBS) and robot[-1] == 1.0


def test_fnv1_32_is_pyhashs_on_python3():
    # pyhash 0.9.3 under Python 3 (measured): fnv1_32()("hello world") == 3799943344 and ("a") == 1627429043;
    # its README's 2805756500 is Python 2's byte string.
    assert calvin.fnv1_32("hello world") == 3799943344 and calvin.fnv1_32("a") == 1627429043


def test_tables_cover_the_34_subtasks():
    names = set(calvin.TASKS)
    assert len(names) == 34 and names == set(calvin.TASK_CATEGORIES) == set(calvin.ORACLE_TASKS) == set(calvin.VAL_INSTRUCTIONS)
    assert calvin.VAL_INSTRUCTIONS["open_drawer"] == "pull the handle to open the drawer"
    assert calvin.EP_LEN == 360 and calvin.NUM_SEQUENCES == 1000


def test_without_calvin_agent_the_own_generation_is_used(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "calvin_agent", None)  # import fails
    seqs, source = calvin.eval_sequences(10)
    assert source == "vidman" and len(seqs) == 10
    with pytest.raises(FileNotFoundError, match="calvin_env"):
        monkeypatch.setitem(sys.modules, "calvin_env", None)
        calvin.task_oracle()
