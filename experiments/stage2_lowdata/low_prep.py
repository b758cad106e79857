from pathlib import Path
from rich.console import Console
from vidman.pipelines.profiles import ablate_profile
from vidman.pipelines.quickstart import Phases, write_profile, prepare_data

if __name__ == "__main__":
    out = Path("/work/exp/low"); out.mkdir(exist_ok=True)
    prof = ablate_profile("ablate")
    write_profile(out, "ablate", prof)
    prepare_data(out, prof, Phases(out), Console(), 2)
