"""WindowSource: the training batch's wrist frames follow the window (current frame, or the m history frames)."""
import numpy as np
import torch

from vidman.config import WindowConfig
from vidman.data.latents import EncodedData
from vidman.data.normalize import Normalizer
from vidman.data.windows import WindowSource
def _data(frames=30, episode=15):
    ends = np.cumsum(np.full(frames // episode, episode))
    ep = np.repeat(np.arange(frames // episode), episode)
    lat = torch.arange(frames, dtype=torch.float32)[:, None, None, None].expand(frames, 4, 2, 2).clone()
    return EncodedData(latents={"corner": lat, "wrist": -lat}, state=torch.zeros(frames, 2), action=torch.zeros(frames, 3),
                       task=torch.zeros(frames, dtype=torch.long), episode=ep, ep_from=(ends - episode)[ep], ep_to=ends[ep],
                       tasks=["t"], text=torch.zeros(1, 1, 8), text_mask=torch.ones(1, 1, dtype=torch.bool), fps=10.0)


def test_wrist_history_gathers_the_history_frames():
    stats = {"action": {"min": -np.ones(3), "max": np.ones(3)}, "observation.state": {"mean": np.zeros(2), "std": np.ones(2)}}
    norm = Normalizer(stats, {"action": "min_max", "observation.state": "mean_std"})
    w = WindowConfig(cameras=("corner",), wrist_cameras=("wrist",), history=2, future=2, interval=3, chunk=4)
    idx = np.array([0, 7, 16, 29])  # episode starts clamp the older frame
    now = WindowSource(_data(), w, normalizer=norm).batch(idx)
    hist = WindowSource(_data(), w, normalizer=norm, wrist_history=True).batch(idx)
    assert now["wrist"].shape == (4, 1, 4, 2, 2) and hist["wrist"].shape == (4, 2, 4, 2, 2)
    frame = lambda x: (-x[:, :, 0, 0, 0]).long().tolist()  # noqa: E731  the wrist latent holds -frame
    assert frame(now["wrist"]) == [[0], [7], [16], [29]]
    assert frame(hist["wrist"]) == [[0, 0], [4, 7], [15, 16], [26, 29]]
    # the same frames as the video's history
    assert torch.equal(-hist["wrist"][:, :, 0], now["video"][:, 0, :2])
