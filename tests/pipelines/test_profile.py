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


def test_a_run_made_before_a_profile_field_existed_resumes_at_its_default_and_not_at_another(tmp_path):
    prof = profile("quick")
    old = {"budget": "quick", **json.loads(json.dumps(dataclasses.asdict(prof)))}
    del old["shift_views"], old["shift_pad"]  # a profile.json written before image augmentation existed
    (tmp_path / "profile.json").write_text(json.dumps(old))
    write_profile(tmp_path, "quick", prof)  # augmentation off: the same run
    (tmp_path / "profile.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"shift_views=0 there, 4 now"):
        write_profile(tmp_path, "quick", dataclasses.replace(prof, shift_views=4))
