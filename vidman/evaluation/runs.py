"""Evaluation of a run directory: offline action metrics, closed-loop success, video prediction.

Each function reads RUN_DIR (run.json, model/), writes its results beside them (offline.json,
eval/eval.json, video_pred/) and returns them. ``eval_offline`` and ``eval_metaworld`` take either
policy type (``vidman.models.load_policy`` picks the class the model directory records); the only
per-type step is how the held-out windows are read (``HELD_OUT_WINDOWS``: VAE latents for VidMan,
pixels for BC). ``predict_video`` scores a stage-1 world model. The run directory itself (run.json,
checkpoints, a kept checkpoint as a run of its own) is ``vidman.runs``'.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vidman.data.frames import resize_frames
from vidman.data.latents import encode_datasets
from vidman.data.normalize import normalize_by_dataset
from vidman.data.video_folder import load_source, source_frames
from vidman.data.windows import WindowSource
from vidman.errors import InvalidInput
from vidman.evaluation.closed_loop import evaluate_metaworld
from vidman.evaluation.offline import (GRIPPER_THRESHOLD_METAWORLD, MSE_NORMALIZATION, minmax_normalizer,
                                       offline_metrics, save_offline)
from vidman.io import save_json
from vidman.models.policy import load_policy, policy_cameras
from vidman.runs import read_run
from vidman.sim.collect import read_collection


class _CachedText:
    """A text 'encoder' over a policy's stored instruction embeddings (``Policy.instructions``: (L, D), (L,) each)."""

    def __init__(self, policy):
        self.policy = policy

    def encode(self, texts):
        embs = [self.policy.instructions.get(t) for t in texts]
        return torch.stack([e for e, _ in embs]).cpu(), torch.stack([m for _, m in embs]).cpu()


def _camera_maps(run: dict, roots: list[str]) -> list[dict] | None:
    """A mixture run's camera roles for these datasets (each its own map, if it was one of the run's)."""
    maps = run.get("camera_maps")
    if not maps:
        return None
    known = {str(Path(d).resolve()): m for d, m in zip(run["data"], maps)}
    return [known.get(str(Path(r).resolve()), {}) for r in roots]


def _window_starts(data, episodes: np.ndarray, count: int, span: int) -> np.ndarray:
    """Up to ``count`` current frames spread over ``episodes`` whose whole window is inside the episode."""
    cand = []
    for e in episodes:
        fr = np.flatnonzero(data.episode == e)
        lo, hi = fr[0] + span[0], fr[-1] - span[1]
        if hi >= lo:
            cand.append(np.linspace(lo, hi, num=3).round().astype(int))
    if not cand:
        raise InvalidInput("no held-out window fits inside the chosen episodes; choose longer episodes")
    cand = np.unique(np.concatenate(cand))
    return cand[np.linspace(0, len(cand) - 1, num=min(count, len(cand))).round().astype(int)]


@dataclass
class PredictConfig:
    """How ``predict_video`` samples and scores a stage-1 run (``vidman predict-video``'s flags)."""

    episodes: list[int] | None = None  # episode indices (None: the run's held-out episodes)
    samples: int = 8  # windows to predict
    steps: int = 50  # DDIM steps
    guidance: float = 1.0  # classifier-free guidance scale
    seed: int = 0  # sampling seed
    out: str | None = None  # output directory (None: RUN_DIR/video_pred)
    fid_weights: str | None = None  # TorchScript Inception feature extractor for FID (None: no FID)
    fvd_weights: str | None = None  # TorchScript I3D feature extractor for FVD (None: no FVD)

    def __post_init__(self) -> None:
        for name in ("samples", "steps"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"PredictConfig.{name} must be >= 1, got {getattr(self, name)}")


def predict_video(run_dir: str, data: str, cfg: PredictConfig | None = None) -> dict:
    """Sample future frames for held-out windows; write a PNG grid and PSNR/SSIM vs the copy baseline."""
    from vidman.models.world_model import load_world_model

    cfg = cfg or PredictConfig()
    out = Path(cfg.out) if cfg.out else Path(run_dir) / "video_pred"
    out.mkdir(parents=True, exist_ok=True)
    model, tokenizer, text_cfg, image_size = load_world_model(run_dir)
    run = read_run(run_dir)
    encoded, eps, cur, batch = _held_out_video_windows(model.cfg.window, run, data, tokenizer, text_cfg, image_size, cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    pred = model.sample(batch["video"], batch["text"], batch["text_mask"], steps=cfg.steps, guidance=cfg.guidance,
                        generator=gen)
    truth = _true_frames(data, encoded, cur, model.cfg.window, _camera_maps(run, [data]), image_size)
    metrics, decoded, anchored = _video_metrics(model.cfg.window, pred, batch["video"], truth, tokenizer, cfg)
    metrics["settings"] = {"ddim_steps": cfg.steps, "guidance": cfg.guidance, "samples": int(len(cur)),
                           "episodes": eps.tolist(), "seed": cfg.seed}
    m = model.cfg.window.history
    # columns: true history | true future | predicted future, decoded | the same, history-anchored
    _write_grid(truth[:, :m], truth[:, m:], decoded[:, m:], anchored, path=out / "grid.png")
    save_json(out / "metrics.json", _jsonable(metrics))
    return _video_summary(metrics, out / "grid.png", cfg)


def _held_out_video_windows(w, run: dict, data: str, tokenizer, text_cfg, image_size: int, cfg: PredictConfig):
    """The dataset's latents, the episodes scored (``cfg.episodes``; else the run's held-out episodes in
    this dataset, else its last two), the current frames of up to ``cfg.samples`` windows inside them,
    and their batch."""
    from vidman.models.text import TextEncoder

    encoded = encode_datasets([data], w.cameras, tokenizer, TextEncoder(text_cfg), image_size, with_actions=False,
                              camera_maps=_camera_maps(run, [data]), latent_dtype=run.get("latent_dtype", "float32"))
    present = np.unique(encoded.episode)
    episodes = cfg.episodes
    if episodes is None:  # the run's held-out episodes that belong to this dataset, else its last two
        episodes = [e for e in run.get("val_episodes") or [] if e in present] or present[-2:]
    eps = np.asarray(episodes)
    unknown = sorted(set(eps.tolist()) - set(present.tolist()))
    if unknown:
        raise InvalidInput(f"{data}: no episodes {unknown}; it has episodes 0..{present[-1]}")
    offs = w.frame_offsets
    cur = _window_starts(encoded, eps, cfg.samples, (-offs[0], offs[-1]))
    source = WindowSource(encoded, w, frames=cur, with_actions=False)
    return encoded, eps, cur, source.batch(np.arange(len(cur)))


def _true_frames(data: str, encoded, cur: np.ndarray, w, cams: list[dict] | None, image_size: int) -> torch.Tensor:
    """The real frames (B, T, 3, S, S) of the first camera in the windows at ``cur``, decoded from the dataset's
    videos (only the episodes they fall in) and resized as the model's were."""
    from vidman.data.windows import window_indices

    meta = load_source(data)  # a LeRobot dataset or a video index
    idx, _ = window_indices(cur, encoded.ep_from[cur], encoded.ep_to[cur], w.frame_offsets)  # (B, m+n)
    used = np.unique(encoded.episode[idx.reshape(-1)])  # decode only these episodes, not the dataset
    cam = w.cameras[0]
    key = (cams[0] if cams else {}).get(cam, cam)
    # resized as read (each frame on its own: the same values), so a video index's frames of several sizes stack
    real = torch.cat([resize_frames(torch.from_numpy(f), image_size) for _, f in source_frames(meta, key, episodes=used.tolist())])
    starts = np.cumsum(np.r_[0, [meta.episodes[e]["length"] for e in used]])[:-1]  # where each begins in `real`
    at = starts[np.searchsorted(used, encoded.episode[idx])] + idx - encoded.ep_from[idx]  # (B, m+n) rows of `real`
    return real[torch.as_tensor(at.reshape(-1))].unflatten(0, idx.shape)  # (B, T, 3, S, S)


def _video_metrics(w, pred: torch.Tensor, video: torch.Tensor, truth: torch.Tensor, tokenizer, cfg: PredictConfig):
    """The predicted futures (first camera) scored against the real ones: decoded, beside copying the last
    history frame (real and through the VAE), the VAE's own reconstruction, latent MSE, history-anchored
    decoding, FID / FVD where their weights are given. Returns (metrics, decoded, anchored)."""
    from vidman.evaluation.video import fid, fvd, paired_psnr_gain, video_prediction_metrics
    from vidman.models.world_model import history_anchor, mse_per_frame

    m, per, b = w.history, w.num_frames, len(pred)
    with torch.inference_mode():
        lat = pred[:, :, :per].permute(0, 2, 1, 3, 4).flatten(0, 1)  # first camera's frames (B*T, C, h, w)
        decoded = tokenizer.decode(lat).clamp(0, 1).unflatten(0, (b, per))  # (B, T, 3, S, S)
        recon = tokenizer.decode(video[:, :, :per].permute(0, 2, 1, 3, 4).flatten(0, 1)).clamp(0, 1).unflatten(0, (b, per))
    # model vs the real future, beside copying the real last history frame; the prediction also carries
    # the VAE's reconstruction error, so the copy baseline is also given through the same VAE, and the
    # VAE's own reconstruction of the future is the ceiling
    metrics = video_prediction_metrics(decoded[:, m:], truth[:, m:], truth[:, :m])
    metrics["copy_last_frame_decoded"] = video_prediction_metrics(decoded[:, m:], truth[:, m:], recon[:, :m])["copy_last_frame"]
    metrics["vae_reconstruction"] = video_prediction_metrics(recon[:, m:], truth[:, m:])["model"]
    # the dynamics alone, free of the VAE's reconstruction error: future latents vs the true ones,
    # beside the last history latent copied forward
    z_true, z_pred = video[:, :, :per], pred[:, :, :per]  # (B, C, T, h, w), first camera
    z_copy = history_anchor(z_true, w)  # every frame replaced by the last history frame
    lat_model = mse_per_frame(z_pred[:, :, m:], z_true[:, :, m:]).tolist()
    lat_copy = mse_per_frame(z_copy[:, :, m:], z_true[:, :, m:]).tolist()
    metrics["latent_mse"] = {"model": lat_model, "copy_last_frame": lat_copy,
                             "model_mean": float(np.mean(lat_model)), "copy_last_frame_mean": float(np.mean(lat_copy))}
    # history-anchored decoding: the real last history frame plus the decoded change D(z_future) - D(z_last),
    # so the VAE's static reconstruction error cancels; predicting "no change" gives exactly the copy baseline
    anchored = (truth[:, m - 1:m] + decoded[:, m:] - recon[:, m - 1:m]).clamp(0, 1)
    metrics["anchored"] = video_prediction_metrics(anchored, truth[:, m:])["model"]
    copy = metrics["copy_last_frame"]
    metrics["gain_over_copy"] = {"decoded": paired_psnr_gain(metrics["model"], copy),
                                 "anchored": paired_psnr_gain(metrics["anchored"], copy)}
    # FID / FVD need feature-extractor weights that cannot ship here: computed only when given
    metrics["fid"] = fid(truth[:, m:].flatten(0, 1), decoded[:, m:].flatten(0, 1), cfg.fid_weights) if cfg.fid_weights else None
    metrics["fvd"] = fvd(truth, torch.cat([truth[:, :m], decoded[:, m:]], 1), cfg.fvd_weights) if cfg.fvd_weights else None
    return metrics, decoded, anchored


def _video_summary(metrics: dict, grid: Path, cfg: PredictConfig) -> dict:
    """``predict_video``'s return value: the headline figures of ``metrics`` (metrics.json holds them all)."""
    return {"grid": str(grid), "psnr": metrics["model"].get("psnr_mean"),
            "psnr_copy_last_frame": (metrics["copy_last_frame"] or {}).get("psnr_mean"),
            "psnr_copy_last_frame_decoded": metrics["copy_last_frame_decoded"].get("psnr_mean"),
            "psnr_vae_reconstruction": metrics["vae_reconstruction"].get("psnr_mean"),
            "psnr_anchored": metrics["anchored"].get("psnr_mean"),
            "latent_mse": metrics["latent_mse"]["model_mean"],
            "latent_mse_copy_last_frame": metrics["latent_mse"]["copy_last_frame_mean"],
            "gain_over_copy_db": metrics["gain_over_copy"]["decoded"]["gain_db"],
            "gain_over_copy_anchored_db": metrics["gain_over_copy"]["anchored"]["gain_db"],
            "ssim": metrics["model"].get("ssim_mean"), "ssim_copy_last_frame": (metrics["copy_last_frame"] or {}).get("ssim_mean"),
            "fid": metrics["fid"] if cfg.fid_weights else "not computed: pass --fid-weights (a TorchScript Inception feature extractor)",
            "fvd": metrics["fvd"] if cfg.fvd_weights else "not computed: pass --fvd-weights (a TorchScript I3D feature extractor)"}


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return np.asarray(x).tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def _write_grid(history: torch.Tensor, future: torch.Tensor, *preds: torch.Tensor, path: Path, scale: int = 2) -> None:
    """Rows: samples; column groups: true history | true future | each predicted future (white gutters)."""
    from PIL import Image

    def row(frames):  # (T, 3, S, S) -> (S, T*(S+2), 3)
        f = (frames.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
        pad = np.full((f.shape[1], 2, 3), 255, np.uint8)
        return np.concatenate([np.concatenate([x, pad], 1) for x in f], 1)

    gutter = lambda h: np.full((h, 8, 3), 255, np.uint8)  # noqa: E731
    rows = []
    for groups in zip(history, future, *preds):
        parts = [row(g) for g in groups]
        sep = gutter(parts[0].shape[0])
        rows.append(np.concatenate([x for p in parts for x in (p, sep)][:-1], 1))
        rows.append(np.full((4, rows[-1].shape[1], 3), 255, np.uint8))
    img = Image.fromarray(np.concatenate(rows, 0))
    img.resize((img.width * scale, img.height * scale), Image.NEAREST).save(path)


def _vidman_windows(policy, run: dict, roots: list[str], episodes: np.ndarray):
    """A VidMan policy's windows of ``episodes``: VAE latents of its cameras (the run's camera maps and latent dtype)."""
    encoded = encode_datasets(roots, policy.cameras, policy.tokenizer, _CachedText(policy), policy.cfg.image_size,
                              camera_maps=_camera_maps(run, roots), latent_dtype=run.get("latent_dtype", "float32"))
    frames = encoded.frames_of(episodes)
    return encoded, WindowSource(encoded, policy.window, frames=frames, normalizer=policy.normalizer,
                                 wrist_history=policy.cfg.wrist_history)


def _bc_windows(policy, run: dict, roots: list[str], episodes: np.ndarray):
    """A BC policy's windows of ``episodes``: the frames as uint8 pixels at its image size."""
    from vidman.data.pixels import PixelSource, load_frame_data

    encoded = load_frame_data(roots, policy.window.cameras, policy.cfg.image_size, _CachedText(policy))
    return encoded, PixelSource(encoded, policy.window, policy.normalizer, encoded.frames_of(episodes))


# policy_type -> (policy, run.json, dataset roots, episodes) -> (EncodedData, the source of those episodes' model
# batches, in frame order): the one step of offline evaluation that differs between policy types
HELD_OUT_WINDOWS = {"vidman": _vidman_windows, "bc": _bc_windows}


def eval_offline(run_dir: str, data=None, episodes=None, seed: int = 0, batch_size: int = 64) -> dict:
    """Octo's offline metrics of a run's policy (VidMan or BC) on held-out episodes, beside the dataset-mean
    baseline; writes RUN_DIR/offline.json and the first episode's actions to RUN_DIR/offline_episode.npz."""
    run = read_run(run_dir)
    policy = load_policy(Path(run_dir) / "model", seed=seed)
    eps = np.asarray(episodes if episodes is not None else run.get("val_episodes") or [])
    if len(eps) == 0:
        raise InvalidInput(f"{run_dir}: no held-out episodes recorded; pass --episodes")
    encoded, source = HELD_OUT_WINDOWS[policy.policy_type](policy, run, data or run["data"], eps)
    frames = source.frames
    train_frames = np.setdiff1d(np.arange(len(encoded)), frames)
    gen = torch.Generator().manual_seed(seed)
    gts, preds = [], []
    with torch.inference_mode():
        for i in range(0, len(frames), batch_size):
            b = source.batch(np.arange(i, min(i + batch_size, len(frames))))
            act = policy.sample_chunk(b, gen)  # (B, h, A) normalised
            owner = encoded.dataset[frames[i : i + batch_size]]  # a mixture's own per-dataset statistics
            preds.append(normalize_by_dataset(policy.normalizer, "action", act, owner, inverse=True)[:, 0].numpy())
            gts.append(encoded.action[torch.as_tensor(frames[i : i + batch_size])].numpy())
    gt, pred = np.concatenate(gts), np.concatenate(preds)
    norm = minmax_normalizer(encoded.action[torch.as_tensor(train_frames)].numpy())
    kw = dict(rotation_dims=None if gt.shape[1] < 6 else (3, 4, 5), gripper_index=-1,
              gripper_threshold=GRIPPER_THRESHOLD_METAWORLD if gt.shape[1] == 4 else 0.5)
    metrics = offline_metrics(gt, pred, norm(gt), norm(pred), **kw)
    mean_action = np.broadcast_to(encoded.action[torch.as_tensor(train_frames)].numpy().mean(0), gt.shape)
    baseline = offline_metrics(gt, mean_action, norm(gt), norm(mean_action), **kw)
    result = {**metrics, "baseline_mean_action": baseline, "episodes": eps.tolist(), "windows": int(len(frames)),
              "mse_normalization": MSE_NORMALIZATION}
    first = frames[encoded.episode[frames] == eps[0]]
    n = len(first)
    save_offline(Path(run_dir) / "offline.json", _jsonable(result), gt[:n], pred[:n],
                 dim_names=["dx", "dy", "dz", "gripper"] if gt.shape[1] == 4 else None)
    return _jsonable(result)


@dataclass
class EvalConfig:
    """How ``eval_metaworld`` scores a run (``vidman eval metaworld``'s flags)."""

    tasks: str | None = None  # comma list (None: the tasks of the run's collection)
    episodes_per_task: int = 10  # held-out configurations per task
    seed: int = 0  # the policy's sampling and the episodes
    workers: int = 2  # parallel simulator processes
    max_steps: int = 500  # episode step limit
    videos_per_task: int = 2  # episodes per task saved as MP4
    server: str | None = None  # ws://host:port: the policy behind a vidman/openpi server instead of in-process
    api_key: str | None = None  # that server's key
    out: str | None = None  # output directory (None: RUN_DIR/eval, or RUN_DIR/eval_<override>)
    n_action_steps: int | None = None  # override of the actions executed per chunk (Policy.set_execution)
    temporal_ensemble: float | None = None  # override: ACT temporal ensembling coefficient

    def __post_init__(self) -> None:
        for name in ("episodes_per_task", "workers", "max_steps"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"EvalConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.videos_per_task < 0:
            raise InvalidInput(f"EvalConfig.videos_per_task must be >= 0, got {self.videos_per_task}")


def eval_metaworld(run_dir: str | None, cfg: EvalConfig | None = None) -> dict:
    """Closed-loop success of a run's policy (VidMan or BC; in-process, or behind ``cfg.server``) on held-out
    configurations; writes OUT/eval.json. ``n_action_steps`` / ``temporal_ensemble`` override how the
    policy executes its chunks (``Policy.set_execution``); OUT defaults to RUN_DIR/eval, or with an
    override to RUN_DIR/eval_<override> (``execution_tag``), so the default evaluation is kept."""
    cfg = cfg or EvalConfig()
    tasks, server, api_key, out, seed = cfg.tasks, cfg.server, cfg.api_key, cfg.out, cfg.seed
    n_action_steps, temporal_ensemble = cfg.n_action_steps, cfg.temporal_ensemble
    if run_dir is None and (server is None or out is None):
        raise InvalidInput("give RUN_DIR, or --server together with --out and --tasks")
    run = read_run(run_dir) if run_dir else {"data": []}
    data_root = run["data"][0] if run["data"] else None
    collection = read_collection(data_root) if data_root else {}
    if tasks is None:
        if not collection:
            raise InvalidInput("--tasks is required when the run's dataset has no Meta-World collection record")
        tasks = ",".join(collection["tasks"])
    execution = {k: v for k, v in (("n_action_steps", n_action_steps), ("temporal_ensemble", temporal_ensemble))
                 if v is not None}
    if server:
        from vidman.serving.client import make_client

        if temporal_ensemble:
            raise InvalidInput("--temporal-ensemble runs in-process only (the websocket client executes chunks "
                               "with a receding horizon); drop --server or the option")
        make_policy = functools.partial(make_client, server, api_key, n_action_steps)
        if collection:
            cams, size = tuple(collection.get("cameras") or ("corner",)), int(collection.get("size", 64))
        else:  # no collection record: render what the served policy reads (its server refuses other frames)
            with make_policy() as client:
                cams, size = tuple(client.metadata["cameras"]), int(client.metadata["image_size"])
    else:
        make_policy = functools.partial(load_policy, str(Path(run_dir) / "model"), "cpu", seed, n_action_steps,
                                        temporal_ensemble)
        cams, size = policy_cameras(Path(run_dir) / "model"), int(collection.get("size", 64))
    out_dir = Path(out) if out else Path(run_dir) / ("eval" + execution_tag(execution))
    return evaluate_metaworld(make_policy, tasks, cfg.episodes_per_task, cameras=cams, size=size, seed=seed, out_dir=out_dir,
                              workers=cfg.workers, max_steps=cfg.max_steps, collection_meta=data_root,
                              videos_per_task=cfg.videos_per_task,
                              policy_settings={"execution": execution} if execution else None)


def execution_tag(execution: dict) -> str:
    """The suffix of an evaluation directory run with execution overrides: '' for none, '_n1', '_n10_te0.1'."""
    short = {"n_action_steps": "n", "temporal_ensemble": "te"}
    return "".join(f"_{short[k]}{v:g}" for k, v in execution.items())
