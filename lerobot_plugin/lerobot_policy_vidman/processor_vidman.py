"""LeRobot's processors for vidman's policies: LeRobot's default pipeline (rename, batch, device,
normalise; un-normalise, to CPU) with the modes of each config's ``normalization_mapping``. Frames
stay in [0, 1] (IDENTITY); the policy resizes them as vidman does (``vidman.data.frames.resize_frames``)
and keeps instruction embeddings itself (docs/DESIGN.md, "The LeRobot plugin")."""

from __future__ import annotations

from lerobot.processor import make_default_pre_post_processors

from .configuration_vidman import VidManBCConfig, VidManConfig


def make_vidman_pre_post_processors(config: VidManConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)


def make_vidman_bc_pre_post_processors(config: VidManBCConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
