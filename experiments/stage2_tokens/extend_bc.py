"""Continue the long study's image-BC run of seed K (17742 steps) to N steps in OUT/bc/seedK (a copy of
its record and last checkpoint; resume; constant LR after the 20-step warm-up, so the checkpoint at
step S is the S-step run), checkpoints every 1000 kept: BC at the compute of the finer-token VidMan.
    python experiments/stage2_tokens/extend_bc.py Q L OUT K N   (Q: the quickstart output; L: the long study's output)"""
import shutil
import sys
from pathlib import Path

from vidman.config import WindowConfig
from vidman.training.bc import train_bc
from vidman.training.configs import BCTrainConfig

q, long_dir, out, k, n = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
src, dst = long_dir / "bc" / f"seed{k}", out / "bc" / f"seed{k}"
if not dst.exists():
    (dst / "checkpoints").mkdir(parents=True)
    for f in ("run.json", "metrics.jsonl", "train_result.json"):
        shutil.copy2(src / f, dst / f)
    last = sorted((src / "checkpoints").glob("step-*"))[-1]
    shutil.copytree(last, dst / "checkpoints" / last.name)
    (dst / "BUDGET.txt").write_text(f"{last.name} of the long study's bc/seed{k}, continued to {n} steps: the image-BC baseline at the compute "
                                    "of the finer-token VidMan (benchmarks/equal_compute.py --token-grid 8)\n")
w = WindowConfig(history=2, future=2, interval=3, cameras=("corner",), wrist_cameras=("gripperPOV",))
cfg = BCTrainConfig.resolve(window=w, image_size=64, steps=n, batch_size=32, seed=k, ckpt_every=1000, keep_checkpoints=1000)
train_bc([str(q / "data" / "target")], dst, cfg, progress=False)
print("done", k, n)
