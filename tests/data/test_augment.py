"""Image augmentation by shifted views: the shift, its fixed offsets, the views in the latent cache,
and the training sources (VidMan's WindowSource and BC's BCSource) drawing one view per sample."""
import numpy as np
import pytest
import torch

from vidman.config import WindowConfig
from vidman.data.frames import resize_frames, shift_frames, shift_offsets
from vidman.data.latents import EncodedData, cache_root, encode_datasets
from vidman.data.lerobot import LeRobotMeta, decode_frames
from vidman.data.normalize import Normalizer
from vidman.data.pixels import PixelSource, pixel_window
from vidman.data.windows import WindowSource
from vidman.errors import InvalidInput
from vidman.models.vae import FrameTokenizer, VAEConfig
from vidman.training.configs import BCTrainConfig, Stage2Config

from tests.data.test_windows import _data


def test_a_shift_moves_the_scene_and_replicates_the_edge():
    x = torch.arange(16, dtype=torch.uint8).reshape(1, 4, 4)
    assert shift_frames(x, 0, 0) is x
    s = shift_frames(x, 1, -2)  # pixel (i, j) <- (i + 1, j - 2), clamped
    assert s.dtype == torch.uint8 and s.shape == x.shape
    assert s[0].tolist() == [[4, 4, 4, 5], [8, 8, 8, 9], [12, 12, 12, 13], [12, 12, 12, 13]]
    f = torch.rand(2, 3, 3, 8, 8)  # any leading dims
    assert torch.equal(shift_frames(f, 2, 3)[..., :6, :5], f[..., 2:, 3:])


def test_the_offsets_are_fixed_distinct_and_start_with_the_frame_itself():
    a = shift_offsets(6, 4)
    assert a == shift_offsets(6, 4) and a[0] == (0, 0) and len(set(a)) == 7
    assert all(max(abs(dy), abs(dx)) <= 4 and (dy, dx) != (0, 0) for dy, dx in a[1:])
    assert shift_offsets(0, 4) == [(0, 0)] and len(shift_offsets(8, 1)) == 9
    with pytest.raises(ValueError, match="9 shifted views need more than the 8 distinct shifts of at most 1 px"):
        shift_offsets(9, 1)


@pytest.mark.parametrize("kw, needle", [({"shift_views": -1}, "shift_views must be a non-negative integer"),
                                        ({"shift_views": 30, "shift_pad": 2}, "shift_views / shift_pad: 30 shifted views"),
                                        ({"shift_views": 2, "shift_pad": 0}, "needs shift_pad >= 1")])
def test_bad_shift_settings_are_refused_by_both_arms(kw, needle):
    with pytest.raises(InvalidInput, match=needle):
        Stage2Config.resolve(**kw)
    with pytest.raises(InvalidInput, match=needle):
        BCTrainConfig.resolve(steps=1, **kw)


class _Text:
    identity = "text"

    def encode(self, texts):
        return torch.zeros(len(texts), 2, 4), torch.ones(len(texts), 2, dtype=torch.bool)


def test_the_cache_holds_each_shifted_view_of_the_frames_once(tiny_dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("VIDMAN_CACHE", str(tmp_path / "cache"))
    torch.manual_seed(0)
    tok = FrameTokenizer.from_config(VAEConfig(image_size=16, block_out_channels=(8, 8, 8), norm_num_groups=4))
    shifts = shift_offsets(2, 3)
    data = encode_datasets([str(tiny_dataset)], ("corner",), tok, _Text(), 16, shifts=shifts)
    assert data.shifts == shifts and len(data.shifted) == 2 and data.view(0) is data.latents
    frames = torch.from_numpy(decode_frames(LeRobotMeta.load(tiny_dataset), "corner"))
    with torch.inference_mode():
        for v, (dy, dx) in enumerate(shifts):
            want = tok.encode(shift_frames(resize_frames(frames[:8], 16), dy, dx))
            assert torch.allclose(data.view(v)["corner"][:8], want, atol=1e-5)
    assert not torch.allclose(data.view(1)["corner"], data.view(2)["corner"])
    assert sorted(p.parent.name for p in cache_root().glob("latents/*/*/*/latents.npy")) == sorted(
        ["16-float32"] + [f"16-float32-shift{dy}_{dx}" for dy, dx in shifts[1:]])
    calls = []
    monkeypatch.setattr(tok, "encode", lambda *a, **k: calls.append(1))
    again = encode_datasets([str(tiny_dataset)], ("corner",), tok, _Text(), 16, shifts=shifts)
    assert not calls and torch.equal(again.view(2)["corner"], data.view(2)["corner"])  # all from the cache
    with pytest.raises(ValueError, match=r"the first view must be the frames themselves"):
        encode_datasets([str(tiny_dataset)], ("corner",), tok, _Text(), 16, shifts=shifts[1:])


def _views_data(views=3):
    """test_windows' data (latent = frame number, wrist = -frame) with views 1.. adding 1000 * view."""
    data = _data()
    data.action = torch.randn(len(data), 3, generator=torch.Generator().manual_seed(0))
    data.shifted = [{c: x + (1000 if c == "corner" else -1000) * v for c, x in data.latents.items()} for v in range(1, views)]
    data.shifts = shift_offsets(views - 1, 2)
    return data


def test_the_window_source_draws_one_view_per_sample_for_every_frame_and_camera():
    stats = {"action": {"min": -np.ones(3), "max": np.ones(3)}, "observation.state": {"mean": np.zeros(2), "std": np.ones(2)}}
    norm = Normalizer(stats, {"action": "min_max", "observation.state": "mean_std"})
    w = WindowConfig(cameras=("corner",), wrist_cameras=("wrist",), history=2, future=2, interval=3, chunk=4)
    data = _views_data()
    frames = np.arange(5, 25)
    plain = WindowSource(data, w, frames=frames, normalizer=norm)
    src = WindowSource(data, w, frames=frames, normalizer=norm, views=3)
    assert len(plain) == 20 and len(src) == 60
    pos = np.array([0, 7, 27, 41, 59])  # views 0, 0, 1, 2, 2 of frames 5, 12, 12, 6, 24
    b, ref = src.batch(pos), plain.batch(pos % 20)
    view = (b["video"][:, 0, :, 0, 0] // 1000).long()  # (B, T): the view of every frame of a sample
    assert view.tolist() == [[v] * 4 for v in (0, 0, 1, 2, 2)]
    assert torch.equal(b["video"] % 1000, ref["video"]) and torch.equal(b["action"], ref["action"])
    assert (-b["wrist"][:, 0, 0, 0, 0] // 1000).long().tolist() == [0, 0, 1, 2, 2]
    hist = WindowSource(data, w, frames=frames, normalizer=norm, views=3, wrist_history=True).batch(pos)
    assert torch.equal(-hist["wrist"][:, :, 0], hist["video"][:, 0, :2])
    # two datasets weighted 1 : 3: every view repeats the positions' weights of the frames themselves
    data.dataset, data.roots = (np.arange(len(data)) >= 15).astype(np.int64), ["a", "b"]
    weighted = WindowSource(data, w, frames=frames, normalizer=norm, views=3, weights=[1.0, 3.0]).sample_weights
    one = WindowSource(data, w, frames=frames, normalizer=norm, weights=[1.0, 3.0]).sample_weights
    assert len(set(one.tolist())) == 2 and all(np.array_equal(weighted[v * 20:(v + 1) * 20], one) for v in range(3))
    with pytest.raises(ValueError, match=r"views=4: the data holds 3 view\(s\)"):
        WindowSource(data, w, frames=frames, normalizer=norm, views=4)


def test_bc_takes_the_same_shifts_on_its_pixels():
    import vidman.training.bc as bcmod
    from vidman.data.normalize import action_stats
    from vidman.data.windows import episode_bounds

    n, size = 12, 8
    ep, lo, hi = episode_bounds(np.asarray([7, 5]))
    pix = torch.randint(0, 255, (n, 3, size, size), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    data = EncodedData(latents={"corner": pix, "gripperPOV": 255 - pix}, state=torch.zeros(n, 2),
                       action=torch.randn(n, 3), task=torch.as_tensor(ep), episode=ep, ep_from=lo, ep_to=hi,
                       tasks=["a", "b"], text=torch.zeros(2, 1, 4), text_mask=torch.ones(2, 1, dtype=torch.bool), fps=10.0)
    w = pixel_window(WindowConfig(history=2, interval=3, chunk=4, wrist_cameras=("gripperPOV",)))
    norm = Normalizer(action_stats(data, np.arange(n)), bcmod.NORMALIZATION)
    shifts = shift_offsets(2, 3)
    src, plain = PixelSource(data, w, norm, shifts=shifts), PixelSource(data, w, norm)
    assert len(src) == 3 * n
    pos = np.array([3, 3 + n, 3 + 2 * n, 10 + 2 * n])
    b, ref = src.batch(pos), plain.batch(pos % n)
    for k, v in enumerate([0, 1, 2, 2]):
        for c in w.cameras:
            assert torch.equal(b["frames"][c][k], shift_frames(ref["frames"][c][k], *shifts[v]))
    assert torch.equal(b["action"], ref["action"]) and not torch.equal(b["frames"]["corner"][1], ref["frames"]["corner"][1])
    assert torch.equal(pix, data.latents["corner"])  # the stored frames are never shifted in place
