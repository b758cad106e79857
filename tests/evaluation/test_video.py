"""Video-prediction metrics: PSNR/SSIM known cases, copy baseline, Fréchet distance, FID/FVD loading."""

import math

import numpy as np
import pytest
import torch

from vidman.evaluation import video as vm


def _checker(shape, amp):
    """+-amp checkerboard of the given (…, H, W) shape: MSE exactly amp^2."""
    h, w = shape[-2:]
    sign = (torch.arange(h)[:, None] + torch.arange(w)[None, :]) % 2 * 2 - 1
    return amp * sign.float().expand(shape)


def test_identical_frames_inf_psnr_unit_ssim():
    x = torch.rand(2, 3, 3, 16, 16)
    m = vm.frame_metrics(x, x)
    assert m["psnr"] == [math.inf] * 3 and m["psnr_mean"] == math.inf
    np.testing.assert_allclose(m["ssim"], 1.0, atol=1e-5)
    assert m["num_samples"] == 2


def test_known_noise_psnr_20db():
    target = torch.full((2, 2, 3, 16, 16), 0.5)
    noise = _checker(target.shape, 0.1)
    noise[:, 1] *= 0.1  # second offset: amp 0.01 -> MSE 1e-4 -> 40 dB
    m = vm.frame_metrics(target + noise, target)
    np.testing.assert_allclose(m["psnr"], [20.0, 40.0], atol=1e-3)
    assert m["psnr_mean"] == pytest.approx(30.0, abs=1e-3)
    assert m["ssim"][0] < m["ssim"][1] < 1.0
    # uint8 input is scaled by 1/255 and gives the same result as its float version
    u = (torch.rand(1, 1, 3, 16, 16) * 255).to(torch.uint8)
    assert vm.frame_metrics(u, u // 2)["psnr_mean"] == pytest.approx(vm.frame_metrics(u / 255.0, (u // 2) / 255.0)["psnr_mean"])


def test_copy_last_frame_baseline_and_table():
    hist = torch.rand(2, 2, 3, 16, 16) * 0.5
    future = torch.stack([hist[:, -1], hist[:, -1] + 0.1], dim=1)  # unchanged, then shifted by 0.1
    base = vm.copy_last_frame_baseline(hist, future)
    assert base["psnr"][0] == math.inf and base["psnr"][1] == pytest.approx(20.0, abs=1e-3)
    both = vm.video_prediction_metrics(future, future, hist)
    assert both["model"]["psnr_mean"] == math.inf and both["copy_last_frame"]["psnr"][1] == pytest.approx(20.0, abs=1e-3)
    table = vm.format_video_metrics(both)
    assert "copy last frame" in table and "frame +2" in table
    with pytest.raises(ValueError, match="pred shape"):
        vm.frame_metrics(torch.rand(1, 2, 3, 8, 8), torch.rand(1, 3, 3, 8, 8))
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        vm.frame_metrics(torch.rand(1, 2, 8, 8), torch.rand(1, 2, 8, 8))


def test_frechet_distance_closed_form():
    # 1-d: (0 - 3)^2 + 1 + 4 - 2 * sqrt(1 * 4) = 10
    assert vm.frechet_distance([0.0], [[1.0]], [3.0], [[4.0]]) == pytest.approx(10.0)
    # diagonal: |dmu|^2 + sum (sqrt(a) - sqrt(b))^2
    a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 1.0, 9.0])
    mu1, mu2 = np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 3.0])
    expected = 4.0 + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)
    assert vm.frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(expected)
    # a rotated (non-diagonal) covariance against itself, same mean: 0
    r = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    s = r @ np.diag([2.0, 0.5]) @ r.T
    assert vm.frechet_distance(np.zeros(2), s, np.zeros(2), s) == pytest.approx(0.0, abs=1e-8)
    with pytest.raises(ValueError, match="shapes"):
        vm.frechet_distance(np.zeros(2), np.eye(3), np.zeros(2), np.eye(3))


class _ChannelMeanStd(torch.nn.Module):
    """Tiny feature extractor: per-channel mean and std, (N, 3, ...) -> (N, 6)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.flatten(2)
        return torch.cat([flat.mean(-1), flat.std(-1)], dim=1)


def test_fid_fvd_with_scripted_extractor(tmp_path):
    path = tmp_path / "extractor.pt"
    torch.jit.script(_ChannelMeanStd()).save(str(path))
    g = torch.Generator().manual_seed(0)
    real = torch.rand(16, 3, 8, 8, generator=g)
    fake = torch.rand(16, 3, 8, 8, generator=g) * 0.5
    assert vm.fid(real, real, path) == pytest.approx(0.0, abs=1e-6)
    expected = vm.frechet_distance(*vm.feature_statistics(_ChannelMeanStd()(real)), *vm.feature_statistics(_ChannelMeanStd()(fake)))
    assert vm.fid(real, fake, path, batch_size=5) == pytest.approx(expected) and expected > 0.01
    clips = torch.rand(6, 4, 3, 8, 8, generator=g)
    assert vm.fvd(clips, clips, path) == pytest.approx(0.0, abs=1e-6)
    assert vm.fvd(clips, clips * 0.5, path) > 0.01


def test_missing_weights_errors_name_file_and_flag(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"Inception.*--fid-weights.*no weights file"):
        vm.fid(torch.rand(4, 3, 8, 8), torch.rand(4, 3, 8, 8), None)
    missing = tmp_path / "inception.pt"
    with pytest.raises(FileNotFoundError, match=r"--fid-weights PATH \(file not found: .*inception\.pt\)"):
        vm.load_feature_extractor(missing, "fid")
    with pytest.raises(FileNotFoundError, match=r"I3D.*--fvd-weights"):
        vm.fvd(torch.rand(2, 4, 3, 8, 8), torch.rand(2, 4, 3, 8, 8), tmp_path / "i3d.pt")
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="garbage.pt is not a loadable TorchScript"):
        vm.load_feature_extractor(bad, "fid")


def test_paired_psnr_gain_over_the_copy_baseline():
    g = torch.Generator().manual_seed(0)
    truth = torch.rand(4, 2, 3, 8, 8, generator=g)
    good = (truth + 0.01 * torch.randn(truth.shape, generator=g)).clamp(0, 1)  # ~40 dB
    bad = (truth + 0.1 * torch.randn(truth.shape, generator=g)).clamp(0, 1)  # ~20 dB
    gain = vm.paired_psnr_gain(vm.frame_metrics(good, truth), vm.frame_metrics(bad, truth))
    assert gain["frames"] == 8 and gain["frames_better"] == 1.0
    assert 15 < gain["gain_db"] < 25 and 0 < gain["stderr_db"] < 1
    assert vm.paired_psnr_gain(vm.frame_metrics(bad, truth), vm.frame_metrics(good, truth))["frames_better"] == 0.0
    with pytest.raises(ValueError, match="baseline frames"):
        vm.paired_psnr_gain(vm.frame_metrics(good, truth), vm.frame_metrics(good[:2], truth[:2]))
