"""Video-prediction metrics: per-frame PSNR / SSIM, the copy-last-frame baseline, FID and FVD.

PSNR and SSIM come from torchmetrics (data_range 1.0) and are reported per future-frame offset
(index 0 = the first predicted frame) and as means. Every model number should be read beside the
copy-last-frame baseline (the newest history frame repeated as the prediction): a world model that
does not beat it has learned no dynamics.

FID / FVD need pretrained feature extractors (Inception for FID, I3D for FVD) that cannot be
downloaded here. They take a user-supplied TorchScript file (``torch.jit.load``) mapping
(N, 3, H, W) frames (FID) or (N, 3, T, H, W) clips (FVD) in [0, 1] to (N, F) features; a missing
file raises an error saying which weights are needed and which flag passes them. The Fréchet
distance itself is :func:`frechet_distance`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from einops import rearrange, repeat
from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure

DATA_RANGE = 1.0  # frames are floats in [0, 1]

# what each Fréchet metric needs from the user: (network, CLI flag, input layout)
_EXTRACTORS = {
    "fid": ("an Inception-v3 feature extractor", "--fid-weights", "(N, 3, H, W)"),
    "fvd": ("an I3D feature extractor", "--fvd-weights", "(N, 3, T, H, W)"),
}


def _to_float_video(x: Any, name: str) -> torch.Tensor:
    """(B, T, 3, H, W) float32 in [0, 1] from a tensor/array; uint8 is divided by 255."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    t = t.float()
    if t.ndim == 4:
        t = t[None]
    if t.ndim != 5 or t.shape[2] != 3:
        raise ValueError(f"{name} must be (B, T, 3, H, W) or (T, 3, H, W), got shape {tuple(t.shape)}")
    return t


def frame_metrics(pred: Any, target: Any, kernel_size: int = 11) -> dict[str, Any]:
    """PSNR / SSIM of predicted vs true frames, per frame offset and overall.

    pred, target: (B, T, 3, H, W) (or (T, 3, H, W)) floats in [0, 1] or uint8.
    Returns {"psnr": [T], "ssim": [T], "psnr_mean", "ssim_mean", "num_samples"}; per-offset values are
    means over the B samples of per-image scores. Identical frames give PSNR inf and SSIM 1.
    """
    p, t = _to_float_video(pred, "pred"), _to_float_video(target, "target")
    if p.shape != t.shape:
        raise ValueError(f"pred shape {tuple(p.shape)} != target shape {tuple(t.shape)}")
    b = p.shape[0]
    pf, tf = rearrange(p, "b t c h w -> (b t) c h w"), rearrange(t, "b t c h w -> (b t) c h w")
    psnr = peak_signal_noise_ratio(pf, tf, data_range=DATA_RANGE, reduction="none", dim=(1, 2, 3))  # (B*T,)
    ssim = structural_similarity_index_measure(pf, tf, data_range=DATA_RANGE, reduction="none", kernel_size=kernel_size)
    psnr, ssim = rearrange(psnr, "(b t) -> b t", b=b), rearrange(ssim, "(b t) -> b t", b=b)
    return {
        "psnr": psnr.mean(0).tolist(),
        "ssim": ssim.mean(0).tolist(),
        "psnr_mean": float(psnr.mean()),
        "ssim_mean": float(ssim.mean()),
        "num_samples": int(b),
        "psnr_per_sample": psnr.tolist(),  # (B, T): for paired comparisons against a baseline
    }


def paired_psnr_gain(model: dict, baseline: dict) -> dict[str, float]:
    """Per-frame paired comparison of two :func:`frame_metrics` results on the same frames:
    mean PSNR gain (dB) with its standard error, and the fraction of frames where ``model`` is better."""
    a, b = np.asarray(model["psnr_per_sample"], np.float64), np.asarray(baseline["psnr_per_sample"], np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired_psnr_gain: model frames {a.shape} != baseline frames {b.shape}")
    d = (a - b)[np.isfinite(a - b)]
    if d.size == 0:
        return {"gain_db": float("nan"), "stderr_db": float("nan"), "frames_better": float("nan"), "frames": 0}
    se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
    return {"gain_db": float(d.mean()), "stderr_db": se, "frames_better": float((d > 0).mean()), "frames": int(d.size)}


def copy_last_frame_baseline(history: Any, future: Any, kernel_size: int = 11) -> dict[str, Any]:
    """:func:`frame_metrics` of predicting every future frame as the newest history frame.

    history: (B, m, 3, H, W); future: (B, n, 3, H, W).
    """
    h, f = _to_float_video(history, "history"), _to_float_video(future, "future")
    if h.shape[0] != f.shape[0] or h.shape[2:] != f.shape[2:]:
        raise ValueError(f"history shape {tuple(h.shape)} does not match future shape {tuple(f.shape)}")
    pred = repeat(h[:, -1], "b c h w -> b t c h w", t=f.shape[1])
    return frame_metrics(pred, f, kernel_size)


def video_prediction_metrics(pred: Any, future: Any, history: Any | None = None, kernel_size: int = 11) -> dict:
    """``{"model": frame_metrics, "copy_last_frame": baseline or None}``: the layout of
    ``RUN_DIR/video_pred/metrics.json`` that the report reads."""
    return {
        "model": frame_metrics(pred, future, kernel_size),
        "copy_last_frame": None if history is None else copy_last_frame_baseline(history, future, kernel_size),
    }


def format_video_metrics(metrics: dict) -> str:
    """Plain-text table of the model's PSNR / SSIM beside the copy-last-frame baseline."""
    model, base = metrics["model"], metrics.get("copy_last_frame")
    rows = [f"{'':<16}{'PSNR (dB)':>10}{'SSIM':>8}", f"{'model':<16}{model['psnr_mean']:>10.2f}{model['ssim_mean']:>8.3f}"]
    if base:
        rows.append(f"{'copy last frame':<16}{base['psnr_mean']:>10.2f}{base['ssim_mean']:>8.3f}")
    for i, (ps, ss) in enumerate(zip(model["psnr"], model["ssim"])):
        ref = f"   (copy: {base['psnr'][i]:.2f} / {base['ssim'][i]:.3f})" if base else ""
        rows.append(f"  frame +{i + 1:<8}{ps:>10.2f}{ss:>8.3f}{ref}")
    return "\n".join(rows)


# ----------------------------------------------------------------------------- Fréchet distances


def frechet_distance(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray, eps: float = 1e-6) -> float:
    """Fréchet distance between N(mu1, sigma1) and N(mu2, sigma2):
    ``|mu1 - mu2|^2 + tr(s1 + s2 - 2 (s1 s2)^{1/2})`` (the FID / FVD formula)."""
    from scipy import linalg

    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != (mu1.size, mu1.size):
        raise ValueError(f"frechet_distance: shapes mu {mu1.shape}/{mu2.shape}, sigma {s1.shape}/{s2.shape} do not match")
    covmean = linalg.sqrtm(s1 @ s2)
    if not np.all(np.isfinite(covmean)):  # singular product: regularise as pytorch-fid does
        offset = np.eye(s1.shape[0]) * eps
        covmean = linalg.sqrtm((s1 + offset) @ (s2 + offset))
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3):
            raise ValueError(f"frechet_distance: sqrtm has a large imaginary part {np.max(np.abs(covmean.imag)):.3g}")
        covmean = covmean.real
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))


def feature_statistics(features: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean (F,) and covariance (F, F) of features (N, F); needs N >= 2."""
    f = np.asarray(features.detach().cpu() if isinstance(features, torch.Tensor) else features, np.float64)
    if f.ndim != 2 or f.shape[0] < 2:
        raise ValueError(f"feature statistics need (N >= 2, F) features, got shape {f.shape}")
    return f.mean(0), np.cov(f, rowvar=False)


def load_feature_extractor(weights: str | Path | None, kind: str = "fid") -> torch.jit.ScriptModule:
    """Load a TorchScript feature extractor for ``kind`` ("fid" or "fvd"); missing weights raise."""
    if kind not in _EXTRACTORS:
        raise ValueError(f"unknown feature-extractor kind {kind!r}; expected one of {sorted(_EXTRACTORS)}")
    net, flag, layout = _EXTRACTORS[kind]
    need = (
        f"{kind.upper()} needs {net} as a TorchScript file mapping {layout} floats in [0, 1] to (N, F) "
        f"features; pass its path with {flag} PATH"
    )
    if weights is None:
        raise FileNotFoundError(f"{need} (no weights file was given; vidman cannot download them)")
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(f"{need} (file not found: {path})")
    try:
        model = torch.jit.load(str(path), map_location="cpu")
    except Exception as e:  # noqa: BLE001 - re-raised with the file named
        raise ValueError(f"{path} is not a loadable TorchScript file ({e}); {need}") from e
    return model.eval()


@torch.no_grad()
def extract_features(model: torch.nn.Module, inputs: torch.Tensor, batch_size: int = 32) -> np.ndarray:
    """(N, F) features of ``inputs`` (N, ...) in batches; checks the extractor returns 2-d output."""
    out = []
    for i in range(0, inputs.shape[0], batch_size):
        f = model(inputs[i : i + batch_size])
        if f.ndim != 2 or f.shape[0] != inputs[i : i + batch_size].shape[0]:
            raise ValueError(f"feature extractor returned shape {tuple(f.shape)}, expected (N, F)")
        out.append(f.double().cpu().numpy())
    return np.concatenate(out)


def _to_float_images(x: Any, name: str) -> torch.Tensor:
    """(N, 3, H, W) float in [0, 1] from (N, 3, H, W) floats or (N, H, W, 3) uint8."""
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
        if t.ndim == 4 and t.shape[-1] == 3:
            t = rearrange(t, "n h w c -> n c h w")
    if t.ndim != 4 or t.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3, H, W) floats or (N, H, W, 3) uint8, got shape {tuple(t.shape)}")
    return t.float()


def fid(real: Any, fake: Any, weights: str | Path | None, batch_size: int = 32) -> float:
    """FID between real and generated frames (N, 3, H, W) in [0, 1] with the extractor in ``weights``."""
    model = load_feature_extractor(weights, "fid")
    fr = extract_features(model, _to_float_images(real, "real"), batch_size)
    ff = extract_features(model, _to_float_images(fake, "fake"), batch_size)
    return frechet_distance(*feature_statistics(fr), *feature_statistics(ff))


def fvd(real: Any, fake: Any, weights: str | Path | None, batch_size: int = 8) -> float:
    """FVD between real and generated clips (N, T, 3, H, W) in [0, 1] with the I3D in ``weights``."""
    model = load_feature_extractor(weights, "fvd")
    to_clip = lambda v, n: rearrange(_to_float_video(v, n), "n t c h w -> n c t h w")  # noqa: E731
    fr = extract_features(model, to_clip(real, "real"), batch_size)
    ff = extract_features(model, to_clip(fake, "fake"), batch_size)
    return frechet_distance(*feature_statistics(fr), *feature_statistics(ff))


__all__ = [
    "frame_metrics", "copy_last_frame_baseline", "video_prediction_metrics", "format_video_metrics",
    "frechet_distance", "feature_statistics", "load_feature_extractor", "extract_features", "fid", "fvd",
]
