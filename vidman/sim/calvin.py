"""CALVIN's long-horizon benchmark pieces that are data and pure logic (mees/calvin fa03f01, calvin_env 797142c).

- ``TASKS`` / ``TASK_CATEGORIES``: the symbolic pre- and post-conditions of the 34 subtasks that
  ``calvin_agent/evaluation/multistep_sequences.py`` chains (its ``tasks`` and ``task_categories``).
- ``eval_sequences(n)``: the standard evaluation chains. CALVIN's own ``get_sequences`` when
  ``calvin_agent`` is importable; otherwise the same deterministic generation re-implemented here
  (``chain_sequences``): each of the 192 initial states draws its share of chains with numpy's legacy
  generator seeded by the state's position, a chain being 5 distinct subtasks of distinct categories
  whose conditions hold in turn, and the list is shuffled with seed 0. Checked against CALVIN's code
  run with pyhash 0.9.3 and numpy 1.24 (tests/sim/test_calvin.py holds the digest of its 1000 chains).
- ``initial_state(condition)``: ``get_env_state_for_initial_condition``: robot_obs and scene_obs of a
  chain's start, the block positions shuffled with a seed that is pyhash's ``fnv1_32`` of the
  condition's ``str(dict.values())`` (FNV-1, offset 0, over the string's UTF-16-LE bytes, which is
  what pyhash hashes a Python 3 str as; ``fnv1_32`` here).
- ``ORACLE_TASKS``: the task oracle's table (``conf/callbacks/rollout/tasks/new_playtable_tasks.yaml``),
  given to ``calvin_env.envs.tasks.Tasks`` by ``task_oracle()``; success is decided by that class.
- ``VAL_INSTRUCTIONS``: the instruction of each subtask in evaluation
  (``conf/annotations/new_playtable_validation.yaml``; evaluation uses its first and only entry).
"""

from __future__ import annotations

from itertools import product

import numpy as np

from vidman.errors import MissingInput

EP_LEN = 360  # steps per subtask (evaluate_policy.py)
NUM_SEQUENCES = 1000  # chains of the standard evaluation
CHAIN_LENGTH = 5
_BLOCKS = ("red", "blue", "pink")
_SLIDER = ["slider_right", "slider_left"]


def _task_table() -> dict[str, list[dict]]:
    """multistep_sequences.tasks, in its key order (the order numpy's draw of names depends on)."""
    t: dict[str, list[dict]] = {}
    for verb in ("rotate", "push"):
        for c in _BLOCKS:
            for side in ("right", "left"):
                t[f"{verb}_{c}_block_{side}"] = [{"condition": {f"{c}_block": "table", "grasped": 0},
                                                  "effect": {f"{c}_block": "table"}}]
    t["move_slider_left"] = [{"condition": {"slider": "right", "grasped": 0}, "effect": {"slider": "left"}}]
    t["move_slider_right"] = [{"condition": {"slider": "left", "grasped": 0}, "effect": {"slider": "right"}}]
    t["open_drawer"] = [{"condition": {"drawer": "closed", "grasped": 0}, "effect": {"drawer": "open"}}]
    t["close_drawer"] = [{"condition": {"drawer": "open", "grasped": 0}, "effect": {"drawer": "closed"}}]
    lift = {f"{c}_block": "grasped" for c in _BLOCKS}
    for c in _BLOCKS:
        b = f"{c}_block"
        grasp = {b: lift[b], "grasped": 1}
        t[f"lift_{c}_block_table"] = [{"condition": {b: "table", "grasped": 0}, "effect": grasp}]
        t[f"lift_{c}_block_slider"] = [
            {"condition": {b: "slider_left", "slider": "right", "grasped": 0}, "effect": grasp},
            {"condition": {b: "slider_right", "slider": "left", "grasped": 0}, "effect": grasp}]
        t[f"lift_{c}_block_drawer"] = [{"condition": {b: "drawer", "drawer": "open", "grasped": 0}, "effect": grasp}]
    t["place_in_slider"] = [{"condition": {f"{c}_block": "grasped", "slider": side, "grasped": 1},
                             "effect": {f"{c}_block": f"slider_{side}", "grasped": 0}}
                            for c in _BLOCKS for side in ("right", "left")]
    t["place_in_drawer"] = [{"condition": {f"{c}_block": "grasped", "drawer": "open", "grasped": 1},
                             "effect": {f"{c}_block": "drawer", "grasped": 0}} for c in _BLOCKS]
    pairs = [(a, b) for a in _BLOCKS for b in _BLOCKS if a != b]  # (top, bottom): rb, rp, br, bp, pr, pb
    t["stack_block"] = [{"condition": {f"{a}_block": "grasped", f"{b}_block": "table", "grasped": 1},
                         "effect": {f"{a}_block": "stacked_top", f"{b}_block": "stacked_bottom", "grasped": 0}}
                        for a, b in pairs]
    t["unstack_block"] = [{"condition": {f"{a}_block": "stacked_top", f"{b}_block": "stacked_bottom", "grasped": 0},
                           "effect": {f"{a}_block": "table", f"{b}_block": "table"}} for a, b in pairs]
    for light in ("lightbulb", "led"):
        t[f"turn_on_{light}"] = [{"condition": {light: 0, "grasped": 0}, "effect": {light: 1}}]
        t[f"turn_off_{light}"] = [{"condition": {light: 1, "grasped": 0}, "effect": {light: 0}}]
    t["turn_on_lightbulb"], t["turn_off_lightbulb"], t["turn_on_led"], t["turn_off_led"] = (  # CALVIN's key order
        t.pop("turn_on_lightbulb"), t.pop("turn_off_lightbulb"), t.pop("turn_on_led"), t.pop("turn_off_led"))
    t["push_into_drawer"] = [{"condition": {f"{c}_block": "table",
                                            **{f"{o}_block": list(_SLIDER) for o in _BLOCKS if o != c},
                                            "drawer": "open", "grasped": 0},
                              "effect": {f"{c}_block": "drawer", "grasped": 0}} for c in _BLOCKS]
    return t


TASKS = _task_table()
TASK_CATEGORIES = {
    **{f"{v}_{c}_block_{s}": 1 for v in ("rotate", "push") for c in _BLOCKS for s in ("right", "left")},
    "move_slider_left": 2, "move_slider_right": 2, "open_drawer": 3, "close_drawer": 3,
    **{f"lift_{c}_block_{w}": k for c in _BLOCKS for w, k in (("table", 4), ("slider", 5), ("drawer", 6))},
    "place_in_slider": 7, "place_in_drawer": 7,
    "turn_on_lightbulb": 8, "turn_off_lightbulb": 8, "turn_on_led": 8, "turn_off_led": 8,
    "push_into_drawer": 9, "stack_block": 10, "unstack_block": 11,
}
POSSIBLE_CONDITIONS = {  # get_sequences' initial conditions, in its order
    "led": [0, 1], "lightbulb": [0, 1], "slider": ["right", "left"], "drawer": ["closed", "open"],
    "red_block": ["table", "slider_right", "slider_left"], "blue_block": ["table", "slider_right", "slider_left"],
    "pink_block": ["table", "slider_right", "slider_left"], "grasped": [0],
}
_BLOCK = {c: f"block_{c}" for c in _BLOCKS}
ORACLE_TASKS = {  # new_playtable_tasks.yaml: name -> [Tasks method, *args]
    **{f"rotate_{c}_block_{s}": ["rotate_object", _BLOCK[c], d] for c in _BLOCKS for s, d in (("right", -60), ("left", 60))},
    **{f"push_{c}_block_{s}": ["push_object", _BLOCK[c], d, 0] for c in _BLOCKS for s, d in (("right", 0.1), ("left", -0.1))},
    "move_slider_left": ["move_door_rel", "base__slide", 0.15], "move_slider_right": ["move_door_rel", "base__slide", -0.15],
    "open_drawer": ["move_door_rel", "base__drawer", 0.12], "close_drawer": ["move_door_rel", "base__drawer", -0.12],
    **{f"lift_{c}_block_{w}": ["lift_object", _BLOCK[c], z, "table", link] for c in _BLOCKS
       for w, z, link in (("table", 0.05, "base_link"), ("slider", 0.03, "plank_link"), ("drawer", 0.05, "drawer_link"))},
    "place_in_slider": ["place_object", "table", "plank_link"], "place_in_drawer": ["place_object", "table", "drawer_link"],
    "stack_block": ["stack_objects"], "unstack_block": ["unstack_objects"],
    "turn_on_lightbulb": ["toggle_light", "lightbulb", 0, 1], "turn_off_lightbulb": ["toggle_light", "lightbulb", 1, 0],
    "turn_on_led": ["toggle_light", "led", 0, 1], "turn_off_led": ["toggle_light", "led", 1, 0],
    "push_into_drawer": ["push_object_into", ["block_red", "block_blue", "block_pink"], "table", "base_link", "table",
                         "drawer_link"],
}
_LIFT = {"table": "grasp and lift the {} block", "slider": "lift the {} block from the sliding cabinet",
         "drawer": "Take the {} block from the drawer"}
VAL_INSTRUCTIONS = {  # new_playtable_validation.yaml
    **{f"rotate_{c}_block_{s}": f"take the {c} block and rotate it to the {s}" for c in _BLOCKS for s in ("right", "left")},
    **{f"push_{c}_block_{s}": f"go push the {c} block {s}" for c in _BLOCKS for s in ("right", "left")},
    "move_slider_left": "push the sliding door to the left side", "move_slider_right": "push the sliding door to the right side",
    "open_drawer": "pull the handle to open the drawer", "close_drawer": "push the handle to close the drawer",
    **{f"lift_{c}_block_{w}": text.format(c) for c in _BLOCKS for w, text in _LIFT.items()},
    "place_in_slider": "store the grasped block in the sliding cabinet", "place_in_drawer": "store the grasped block in the drawer",
    "push_into_drawer": "slide the block that it falls into the drawer",
    "stack_block": "stack the grasped block", "unstack_block": "remove the stacked block",
    "turn_on_lightbulb": "use the switch to turn on the light bulb", "turn_off_lightbulb": "use the switch to turn off the light bulb",
    "turn_on_led": "press the button to turn on the led light", "turn_off_led": "press the button to turn off the led light",
}


# ------------------------------------------------------------------------- chains (multistep_sequences.py)
def _holds(state: dict, condition: dict) -> bool:
    return all(state[k] in v if isinstance(v, list) else state[k] == v for k, v in condition.items())


def _next_states(state: dict, task: list[dict]) -> list[dict]:
    return [{**state, **alt["effect"]} for alt in task if _holds(state, alt["condition"])]  # flat: no deepcopy


def valid_chain(state: dict, chain) -> bool:
    """CALVIN's ``check_sequence``: categories distinct, and every subtask applies in exactly one way, in turn
    (the cheap category test first: it rejects most draws)."""
    if len({TASK_CATEGORIES[n] for n in chain}) != len(chain):
        return False
    for name in chain:
        after = _next_states(state, TASKS[name])
        if len(after) != 1:
            return False
        state = after[0]
    return True


def initial_conditions() -> list[dict]:
    """The 192 start conditions: one or two blocks on the table, at most one in each half of the slider."""
    keep = lambda v: v.count("table") in (1, 2) and v.count("slider_right") < 2 and v.count("slider_left") < 2  # noqa: E731
    return [dict(zip(POSSIBLE_CONDITIONS, v)) for v in product(*POSSIBLE_CONDITIONS.values()) if keep(v)]


def chain_sequences(num_sequences: int = NUM_SEQUENCES) -> list[tuple[dict, tuple[str, ...]]]:
    """``get_sequences(num_sequences)`` without calvin_agent: [(initial condition, 5 subtask names)]."""
    states = initial_conditions()
    shares = [len(a) for a in np.array_split(range(num_sequences), len(states))]
    names = list(TASKS)
    out = []
    for i, (state, n) in enumerate(zip(states, shares)):
        rng, found = np.random.RandomState(i), []  # get_sequences_for_state2: np.random.seed(i)
        while len(found) < n:
            # np.random.choice(names, 5, replace=False) is permutation(len(names))[:5] in numpy's legacy
            # generator: the same draws, without choice's per-call overhead (most draws are rejected)
            chain = [names[k] for k in rng.permutation(len(names))[:CHAIN_LENGTH]]
            if valid_chain(state, chain):
                found.append(tuple(chain))
        out += [(state, c) for c in found]
    np.random.RandomState(0).shuffle(out)  # under temp_seed(0)
    return out


def eval_sequences(num_sequences: int = NUM_SEQUENCES) -> tuple[list[tuple[dict, tuple[str, ...]]], str]:
    """The evaluation chains and where they came from ("calvin_agent" or "vidman")."""
    try:
        from calvin_agent.evaluation.multistep_sequences import get_sequences
    except ImportError:
        return chain_sequences(num_sequences), "vidman"
    return [(dict(s), tuple(c)) for s, c in get_sequences(num_sequences)], "calvin_agent"


# ------------------------------------------------------------------------- start states (evaluation/utils.py)
ROBOT_OBS = np.array([0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
                      -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0])
_SLIDER_LEFT = np.array([-2.40851662e-01, 9.24044687e-02, 4.60990009e-01])
_SLIDER_RIGHT = np.array([7.03416330e-02, 9.24044687e-02, 4.60990009e-01])
_TABLE = [np.array([5.00000896e-02, -1.20000177e-01, 4.59990009e-01]),
          np.array([2.29995412e-01, -1.19995140e-01, 4.59990010e-01])]


def fnv1_32(text: str) -> int:
    """pyhash.fnv1_32()(text) under Python 3: FNV-1, offset 0, over the UTF-16-LE bytes of the string."""
    h = 0
    for byte in text.encode("utf-16-le"):
        h = ((h * 0x01000193) & 0xFFFFFFFF) ^ byte
    return h


def initial_state(condition: dict) -> tuple[np.ndarray, np.ndarray]:
    """(robot_obs (15,), scene_obs (24,)) of a chain's start (``get_env_state_for_initial_condition``)."""
    rng = np.random.RandomState(fnv1_32(str(condition.values())))
    table = list(_TABLE)
    rng.shuffle(table)
    scene = np.zeros(24)
    scene[0] = 0.28 if condition["slider"] == "left" else 0.0
    scene[1] = 0.22 if condition["drawer"] == "open" else 0.0
    scene[3] = 0.088 if condition["lightbulb"] == 1 else 0.0
    scene[4], scene[5] = condition["lightbulb"], condition["led"]
    rot = (np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
    where = {"slider_right": _SLIDER_RIGHT, "slider_left": _SLIDER_LEFT}
    scene[6:9] = where.get(condition["red_block"], table[0])
    scene[11] = rng.uniform(*rot)
    blue_table = table[1] if condition["red_block"] == "table" else table[0]
    scene[12:15] = where.get(condition["blue_block"], blue_table)
    scene[17] = rng.uniform(*rot)
    scene[18:21] = where.get(condition["pink_block"], table[1])
    scene[23] = rng.uniform(*rot)
    return ROBOT_OBS.copy(), scene


# ------------------------------------------------------------------------- calvin_env (installed by the user)
CALVIN_INSTALL = ("install CALVIN's simulator (Python 3.8 as CALVIN's README): git clone --recurse-submodules "
                  "https://github.com/mees/calvin && cd calvin && sh install.sh")


def task_oracle():
    """CALVIN's task oracle: ``calvin_env.envs.tasks.Tasks`` over ``ORACLE_TASKS``."""
    try:
        from calvin_env.envs.tasks import Tasks
    except ImportError as e:
        raise MissingInput(f"the CALVIN task oracle needs calvin_env ({e}); {CALVIN_INSTALL}") from None
    return Tasks(ORACLE_TASKS)


def make_env(dataset: str, show_gui: bool = False):
    """calvin_env's PlayTableSimEnv of a task's validation folder (``evaluate_policy.make_env``), with the
    scene information the oracle reads."""
    from pathlib import Path

    try:
        from calvin_env.envs.play_table_env import get_env
    except ImportError as e:
        raise MissingInput(f"`vidman eval calvin` needs calvin_env ({e}); {CALVIN_INSTALL}") from None
    folder = Path(dataset) / "validation"
    if not (folder / ".hydra" / "merged_config.yaml").exists():
        raise MissingInput(f"{folder / '.hydra' / 'merged_config.yaml'} not found: --calvin-data is a CALVIN task "
                           "folder such as task_ABC_D (its validation/ holds the environment's configuration)")
    return get_env(folder, show_gui=show_gui)
