"""The image-BC arm of the shifted-views study: BCTrainConfig with VidMan's window, a fixed number of steps
(equal compute for 1000 + 1200 VidMan steps: 9500, docs/results/stage2.md) and the same shifted views as
VidMan's arm (--shift-views / --shift-pad; 0 views = no augmentation).
    python bc.py DATA OUT SEED STEPS VIEWS PAD"""
import sys

from vidman.config import WindowConfig
from vidman.training.bc import train_bc
from vidman.training.configs import BCTrainConfig

data, out, seed, steps, views, pad = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:7])
w = WindowConfig(history=2, future=2, interval=3, cameras=("corner",), wrist_cameras=("gripperPOV",))
cfg = BCTrainConfig.resolve(window=w, image_size=64, steps=steps, batch_size=32, seed=seed, ckpt_every=500,
                            keep_checkpoints=1000, shift_views=views, shift_pad=pad)
train_bc([data], out, cfg, progress=False)
print("done", out)
