"""Resuming a quickstart/ablate directory refuses other settings instead of mixing phases."""
import dataclasses
import json

import pytest

from vidman.pipelines.quickstart import profile, write_profile


def test_resume_with_the_same_settings_is_allowed_and_other_settings_are_refused(tmp_path):
    prof = profile("quick")
    write_profile(tmp_path, "quick", prof)
    write_profile(tmp_path, "quick", prof)  # the same settings again: resuming is fine
    assert json.loads((tmp_path / "profile.json").read_text())["vae_steps"] == prof.vae_steps
    with pytest.raises(ValueError, match=r"vae_steps=2000 there, 800 now; use a new --out"):
        write_profile(tmp_path, "quick", dataclasses.replace(prof, vae_steps=800))
    with pytest.raises(ValueError, match=r"budget='quick' there, 'smoke' now"):
        write_profile(tmp_path, "smoke", profile("smoke"))
    assert json.loads((tmp_path / "profile.json").read_text())["vae_steps"] == 2000  # left as it was
