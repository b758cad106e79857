"""Resuming a quickstart/ablate directory refuses other settings instead of mixing phases."""
import dataclasses
import json

import pytest

from vidman.pipelines.quickstart import profile, write_profile


def test_resume_with_the_same_settings_is_allowed_and_other_settings_are_refused(tmp_path):
    prof = profile("quick")
    write_profile(tmp_path, "quick", prof)
    write_profile(tmp_path, "quick", prof)  # the same settings again: resuming is fine
    assert json.loads((tmp_path / "profile.json").read_text()) == json.loads(json.dumps({"budget": "quick", **dataclasses.asdict(prof)}))
    other = prof.vae_steps + 1
    with pytest.raises(ValueError, match=rf"vae_steps={prof.vae_steps} there, {other} now; use a new --out"):
        write_profile(tmp_path, "quick", dataclasses.replace(prof, vae_steps=other))
    with pytest.raises(ValueError, match=r"budget='quick' there, 'smoke' now"):
        write_profile(tmp_path, "smoke", profile("smoke"))
    assert json.loads((tmp_path / "profile.json").read_text())["vae_steps"] == prof.vae_steps  # left as it was


def test_a_truncated_record_of_a_run_directory_is_one_error_naming_it(tmp_path):
    from vidman.errors import InvalidInput
    from vidman.pipelines.quickstart import Phases

    (tmp_path / "profile.json").write_text('{"budget": "qu')  # a copy cut short
    with pytest.raises(InvalidInput, match=r"profile\.json: cannot read JSON"):
        write_profile(tmp_path, "quick", profile("quick"))
    (tmp_path / "phases.json").write_text("[]")
    with pytest.raises(InvalidInput, match=r"phases\.json: expected a JSON object, got list"):
        Phases(tmp_path)
