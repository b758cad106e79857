from vidman.config import WindowConfig
from vidman.models.stdit import stdit_config
from vidman.models.world_model import WorldModelConfig


def tiny_world(cameras=("corner",), loss_frames="future", prediction_type="epsilon", residual=False, gpt=False, **kw):
    """A 2-block, 32-wide world model over 4x4 latents: fast enough for unit tests. ``gpt``: the VidMan-GPT
    backbone of the same shape (models/gpt.py)."""
    from vidman.models.gpt import gpt_config_for

    w = WindowConfig(cameras=cameras, chunk=4)
    s = stdit_config("tiny", input_size=(len(cameras) * 4, 4, 4), hidden_size=32, depth=2, num_heads=2,
                     caption_channels=8, model_max_length=1, dropout=0.0, **kw)
    return WorldModelConfig(stdit=s, window=w, loss_frames=loss_frames, prediction_type=prediction_type,
                            residual=residual, residual_scale=3.0 if residual else 1.0,
                            gpt=gpt_config_for(s) if gpt else None)


def tiny_policy(instructions=("push the puck to the goal",), wrist=("gripperPOV",), seed=0, chunk=4, gpt=False, **policy_kw):
    """An untrained but complete VidManPolicy (VAE, Normalizer, text cache) over 16 px frames; chunk: h;
    ``gpt``: on a VidMan-GPT backbone."""
    import numpy as np
    import torch

    from vidman.data.normalize import Normalizer
    from vidman.models.action_head import ActionHeadConfig
    from vidman.models.adapter import AdapterConfig
    from vidman.models.vae import FrameTokenizer, VAEConfig
    from vidman.models.vidman import PolicyConfig, VidManPolicy, VidManPolicyConfig

    torch.manual_seed(seed)
    world = tiny_world(gpt=gpt)
    world.window.wrist_cameras = tuple(wrist)
    world.window.chunk = chunk
    cfg = PolicyConfig(world=world, state_dim=4, action_dim=4, image_size=16,
                       head=ActionHeadConfig(action_dim=4, chunk=chunk, cond_dim=32, hidden=32, depth=1, heads=2, inference_steps=3),
                       adapter=AdapterConfig(hidden_size=32, num_heads=2, gate_init=6.0), **policy_kw)
    tok = FrameTokenizer.from_config(VAEConfig(image_size=16, block_out_channels=(8, 8, 8), norm_num_groups=4))
    stats = {"action": {"min": -np.ones(4), "max": np.ones(4)},
             "observation.state": {"mean": np.zeros(4), "std": np.ones(4)}}
    norm = Normalizer(stats, {"action": "min_max", "observation.state": "mean_std"})
    g = torch.Generator().manual_seed(seed)
    emb = [torch.randn(1, 8, generator=g) for _ in instructions]  # (L, D) = (1, 8) each
    config = VidManPolicyConfig(policy=cfg, instructions=list(instructions), fps=20.0, input_image_size=32)
    pol = VidManPolicy(config, norm, tokenizer=tok, seed=seed)  # builds VidManNet(cfg)
    pol.load_text(torch.stack(emb) if emb else torch.zeros(0, 1, 8), torch.ones(len(emb), 1, dtype=torch.bool))
    return pol


def random_obs(seed=0, size=32, instruction="push the puck to the goal", cams=("corner", "gripperPOV")):
    import numpy as np

    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for c in cams},
            "state": rng.normal(size=4).astype(np.float32), "instruction": instruction}


def tiny_bc_policy(instructions=("push the puck to the goal",), cameras=("corner", "gripperPOV"), seed=0, **window_kw):
    """An untrained but complete BCPolicy (Normalizer, pooled text cache) over 16 px frames."""
    import numpy as np
    import torch

    from vidman.config import WindowConfig
    from vidman.data.normalize import Normalizer
    from vidman.models.bc import BCConfig, BCPolicy, BCPolicyConfig, BCPolicyNet

    torch.manual_seed(seed)
    w = WindowConfig(cameras=tuple(cameras), wrist_cameras=(), future=0, chunk=4, **window_kw)
    cfg = BCConfig(image_size=16, cameras=len(cameras), history=w.history, channels=(4, 8), state_dim=4, text_dim=8,
                   action_dim=4, chunk=4, hidden=16, dropout=0.0)
    net = BCPolicyNet(cfg)
    torch.nn.init.normal_(net.mlp[-1].weight, std=0.1)  # actions that depend visibly on the observation
    stats = {"action": {"mean": np.zeros(4), "std": np.ones(4)},
             "observation.state": {"mean": np.zeros(4), "std": np.ones(4)}}
    norm = Normalizer(stats, {"action": "mean_std", "observation.state": "mean_std"})
    g = torch.Generator().manual_seed(seed)
    emb = [torch.randn(8, generator=g) for _ in instructions]  # one pooled (D,) vector each
    pol = BCPolicy(BCPolicyConfig(bc=cfg, window=w, instructions=list(instructions), fps=20.0), norm, net=net, seed=seed)
    pol.load_text(torch.stack(emb)[:, None] if emb else torch.zeros(0, 1, 8), torch.ones(len(emb), 1, dtype=torch.bool))
    return pol
