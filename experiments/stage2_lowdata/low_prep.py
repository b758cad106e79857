"""The low-data profile's shared phases (demos, pretraining videos, VAE) into OUT, as
`vidman ablate --budget ablate` runs them (the profile it records included).
    python experiments/stage2_lowdata/low_prep.py OUT"""
import sys
from pathlib import Path

from rich.console import Console

from vidman.pipelines.profiles import ablate_profile
from vidman.pipelines.quickstart import Phases, prepare_data, write_profile

if __name__ == "__main__":
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    prof = ablate_profile("ablate")
    write_profile(out, "ablate", prof)
    prepare_data(out, prof, Phases(out), Console(), 2)
