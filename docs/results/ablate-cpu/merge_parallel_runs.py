"""Merge a second `vidman ablate` process's finished phases and runs into the first's output directory.

How the recorded ablate-cpu table was produced on 2 cores: two `vidman ablate` processes ran at once,
one thread each, on disjoint --variants subsets, into two output directories A and B. This script
copies B's stage-1 runs, variant runs and phases.json entries into A; `vidman ablate --out A
--budget ablate-cpu --workers 1` then found every phase done and wrote the table of all variants.
    python docs/results/ablate-cpu/merge_parallel_runs.py A B
(Two processes must not share one output directory: each rewrites phases.json from its own record.)
"""
import json, shutil, sys
from pathlib import Path
A, B = Path(sys.argv[1]), Path(sys.argv[2])
pa, pb = json.loads((A / "phases.json").read_text()), json.loads((B / "phases.json").read_text())
for sub in ["stage1", "runs"]:
    for d in (B / sub).iterdir():
        if not (A / sub / d.name).exists():
            shutil.copytree(d, A / sub / d.name)
            print("copied", d)
added = 0
for k, v in pb.items():
    if k not in pa:
        pa[k] = json.loads(json.dumps(v).replace(str(B), str(A)))
        added += 1
(A / "phases.json").write_text(json.dumps(pa, indent=2))
print("added phases", added)
