"""Model directories of the layout before config-driven policies (vidman-policy/1, vidman-bc-policy/1)
load with today's code, migrated in memory, and give the same actions."""
import json

import numpy as np
import pytest

from vidman.models.policy import load_policy, policy_cameras, policy_type

from tests.helpers.legacy import save_legacy
from tests.helpers.tiny import random_obs, tiny_bc_policy, tiny_policy

INSTRUCTIONS = ("push the puck to the goal", "open the drawer")


def _actions(pol):
    chunks = [pol.predict_action_chunk(random_obs(seed=i, instruction=t)) for i in range(2) for t in INSTRUCTIONS]
    pol.reset()
    return np.stack(chunks), np.stack([pol.select_action(random_obs(seed=t)) for t in range(7)])


@pytest.mark.parametrize("make", [tiny_policy, tiny_bc_policy])
def test_an_old_model_directory_loads_with_equal_actions_and_re_saves_in_the_new_layout(tmp_path, make):
    pol = make(instructions=INSTRUCTIONS)
    old = save_legacy(pol, tmp_path / "run" / "model", extra={"val_episodes": [3], "data": ["data/a"]})
    assert sorted(p.name for p in old.iterdir() if p.suffix) == ["config.json", "model.safetensors",
                                                                 "normalizer.safetensors", "text_cache.safetensors"]
    with pytest.warns(FutureWarning, match=r"-policy/1 model directory .* read into the vidman-(bc-)?policy/2 layout"):
        back = load_policy(tmp_path / "run")
    assert type(back) is type(pol) and back.metadata == pol.metadata
    assert back.config.origin == {"val_episodes": [3], "data": ["data/a"]}
    want = _actions(pol)
    got = _actions(back)
    assert all(np.array_equal(a, b) for a, b in zip(want, got))  # bit for bit
    with pytest.warns(FutureWarning):
        assert policy_cameras(tmp_path / "run") == tuple(pol.metadata["cameras"])
    new = back.save_pretrained(tmp_path / "new")
    cfg = json.loads((new / "config.json").read_text())
    assert cfg["format"].endswith("policy/2") and cfg["origin"]["val_episodes"] == [3]
    assert not (new / "text_cache.safetensors").exists()
    again = load_policy(new)
    assert all(np.array_equal(a, b) for a, b in zip(want, _actions(again)))


@pytest.mark.parametrize("make", [tiny_policy, tiny_bc_policy])
def test_an_old_directory_without_policy_type_or_instructions_loads(tmp_path, make):
    pol = make(instructions=())
    old = save_legacy(pol, tmp_path / "model")
    cfg = json.loads((old / "config.json").read_text())
    del cfg["policy_type"]  # written before the key existed: the class is read from the format
    (old / "config.json").write_text(json.dumps(cfg))
    assert not (old / "text_cache.safetensors").exists() and policy_type(old) == pol.policy_type
    with pytest.warns(FutureWarning):
        back = load_policy(old)
    assert back.known_instructions == [] and back.text_emb.shape == (0, *back.config.text_shape)


def test_a_corrupt_old_text_cache_names_the_file(tmp_path):
    old = save_legacy(tiny_policy(), tmp_path / "model")
    f = old / "text_cache.safetensors"
    f.write_bytes(f.read_bytes()[:20])
    with pytest.warns(FutureWarning), pytest.raises(ValueError, match=f"{f}: not a readable safetensors file"):
        load_policy(old)
