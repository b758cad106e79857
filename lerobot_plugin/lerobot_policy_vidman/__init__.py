"""The LeRobot plugin of vidman: ``--policy.type=vidman`` (and ``vidman_bc``) for lerobot-train,
lerobot-eval, lerobot-rollout and lerobot-policy-server. LeRobot imports this package (its
``register_third_party_plugins``), which registers the configurations; the policy and processor
modules are imported by LeRobot's naming convention when first used."""

from .configuration_vidman import VidManBCConfig, VidManConfig

__all__ = ["VidManConfig", "VidManBCConfig"]
