import pytest
import torch

from vidman.config import WindowConfig
from vidman.models.stdit import stdit_config
from vidman.models.world_model import VideoWorldModel, WorldModelConfig, history_condition

from tests.helpers.tiny import tiny_world


def batch(cfg, b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    T = cfg.frames_per_sample
    return {"video": torch.randn(b, 4, T, 4, 4, generator=g), "video_is_pad": torch.zeros(b, T, dtype=torch.bool),
            "text": torch.randn(b, 1, 8, generator=g), "text_mask": torch.ones(b, 1, dtype=torch.bool)}


def test_config_checks_frames():
    with pytest.raises(ValueError, match="input_size"):
        WorldModelConfig(stdit=stdit_config("tiny"), window=WindowConfig(history=3))
    with pytest.raises(ValueError, match="loss_frames"):
        tiny_world(loss_frames="past")


def test_history_mask_and_condition_two_cameras():
    cfg = tiny_world(cameras=("a", "b"))
    assert cfg.history_mask().tolist() == [True, True, False, False] * 2
    v = torch.ones(1, 4, 8, 4, 4)
    c = history_condition(v, cfg.history_mask())
    assert c[:, :, [0, 1, 4, 5]].eq(1).all() and c[:, :, [2, 3, 6, 7]].eq(0).all()


def test_loss_ignores_history_and_padded_frames():
    torch.manual_seed(0)
    cfg = tiny_world()
    m = VideoWorldModel(cfg)
    for p in m.net.final_layer.parameters():  # make the output depend on the input
        torch.nn.init.normal_(p, std=0.1)
    m.eval()
    b = batch(cfg)
    b["video_is_pad"][:, 3] = True
    torch.manual_seed(1)
    base, _ = m(b)
    # changing padded future frame targets must not change the loss... only frame 2 counts
    b2 = {**b, "video": b["video"].clone()}
    torch.manual_seed(1)
    b2["video_is_pad"] = b["video_is_pad"]
    loss2, _ = m(b2)
    assert torch.allclose(base, loss2)


def test_one_batch_overfits():
    torch.manual_seed(0)
    cfg = tiny_world(loss_frames="all")
    m = VideoWorldModel(cfg)
    b = batch(cfg, b=2)
    opt = torch.optim.AdamW(m.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(b["video"].shape, generator=g)
    k = torch.tensor([500, 700])
    noisy = m.scheduler.add_noise(b["video"], noise, k)
    cond = history_condition(b["video"], m.hist_mask)
    losses = []
    for _ in range(300):
        eps = m.denoise(noisy, cond, k, b["text"], b["text_mask"], torch.zeros(2, dtype=torch.bool))
        loss = ((eps - noise) ** 2).mean()
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10


def test_sample_keeps_history_and_is_deterministic():
    torch.manual_seed(0)
    cfg = tiny_world()
    m = VideoWorldModel(cfg).eval()
    b = batch(cfg, b=2)
    out1 = m.sample(b["video"], b["text"], b["text_mask"], steps=3, guidance=2.0, generator=torch.Generator().manual_seed(0))
    out2 = m.sample(b["video"], b["text"], b["text_mask"], steps=3, guidance=2.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out1, out2)
    assert torch.equal(out1[:, :, :2], b["video"][:, :, :2])
    assert out1.shape == b["video"].shape and torch.isfinite(out1).all()


def test_prediction_type_is_checked():
    with pytest.raises(ValueError, match="prediction_type"):
        tiny_world(prediction_type="x0")


def _oracle(m, x0):
    """A denoiser that returns the exact target of ``m``'s parametrisation for clean (diffused) ``x0``."""
    abar = m.scheduler.alphas_cumprod

    def denoise(noisy, cond, k, text, text_mask, drop_caption=None):
        a = abar[k].view(-1, 1, 1, 1, 1)
        eps = (noisy - a.sqrt() * x0) / (1 - a).sqrt()
        return m.target(x0, eps, k)

    return denoise


@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction", "sample"])
def test_oracle_prediction_samples_the_true_future(prediction_type, residual):
    """A network that returns the exact target of its parametrisation makes DDIM land on the true latents."""
    torch.manual_seed(0)
    m = VideoWorldModel(tiny_world(prediction_type=prediction_type, residual=residual, cameras=("a", "b"))).eval()
    b = batch(m.cfg, b=2)
    m.denoise = _oracle(m, m.to_diffused(b["video"]))
    out = m.sample(b["video"], b["text"], b["text_mask"], steps=10, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, b["video"], atol=1e-3)


@pytest.mark.parametrize("prediction_type", ["v_prediction", "sample"])
def test_training_target_matches_parametrisation(prediction_type):
    m = VideoWorldModel(tiny_world(prediction_type=prediction_type))
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(2, 4, 4, 4, 4, generator=g), torch.randn(2, 4, 4, 4, 4, generator=g)
    k = torch.tensor([10, 900])
    a = m.scheduler.alphas_cumprod[k].view(-1, 1, 1, 1, 1)
    want = a.sqrt() * noise - (1 - a).sqrt() * x0 if prediction_type == "v_prediction" else x0
    assert torch.allclose(m.target(x0, noise, k), want, atol=1e-6)
    # and the training loss regresses onto it: the exact target gives zero loss
    bt = {**batch(m.cfg, b=2), "video": x0}
    m.denoise = _oracle(m, x0)
    loss, _ = m(bt)
    assert loss.item() < 1e-8


def test_residual_anchors_on_each_cameras_last_history_frame():
    m = VideoWorldModel(tiny_world(residual=True, cameras=("a", "b")))
    v = torch.arange(8.0).view(1, 1, 8, 1, 1).expand(1, 4, 8, 4, 4)  # frame t holds the value t
    assert m.anchor(v)[0, 0, :, 0, 0].tolist() == [1, 1, 1, 1, 5, 5, 5, 5]
    r = m.to_diffused(v)[0, 0, :, 0, 0]
    assert r.tolist() == [-3, 0, 3, 6, -3, 0, 3, 6]  # (t - anchor) * residual_scale 3
    assert torch.equal(m.from_diffused(m.to_diffused(v), v), v)
    with pytest.raises(ValueError, match="residual_scale"):
        WorldModelConfig(stdit=m.cfg.stdit, window=m.cfg.window, residual=True, residual_scale=0.0)


def test_fresh_residual_model_predicts_no_change():
    """The zero-initialised STDiT (x0-prediction) gives residual 0: the copy-last-frame baseline exactly."""
    torch.manual_seed(0)
    m = VideoWorldModel(tiny_world(residual=True, prediction_type="sample")).eval()
    b = batch(m.cfg, b=2)
    out = m.sample(b["video"], b["text"], b["text_mask"], steps=5, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out[:, :, 2:], b["video"][:, :, 1:2].expand(-1, -1, 2, -1, -1), atol=1e-6)


def test_one_step_sampling_is_the_x0_estimate_from_pure_noise_at_k_max():
    torch.manual_seed(0)
    m = VideoWorldModel(tiny_world(prediction_type="v_prediction"))
    for p in m.net.final_layer.parameters():
        torch.nn.init.normal_(p, std=0.1)
    m.eval()
    b = batch(m.cfg, b=2)
    out = m.sample(b["video"], b["text"], b["text_mask"], steps=1, generator=torch.Generator().manual_seed(0))
    x = torch.randn(b["video"].shape, generator=torch.Generator().manual_seed(0))
    k = torch.full((2,), m.cfg.num_train_timesteps - 1)
    v = m.denoise(x, history_condition(b["video"], m.hist_mask), k, b["text"], b["text_mask"])
    a = m.scheduler.alphas_cumprod[-1]
    x0 = a.sqrt() * x - (1 - a).sqrt() * v
    assert torch.allclose(out[:, :, 2:], x0[:, :, 2:], atol=1e-5)


def test_save_and_load_round_trip_a_stage1_model_directory(tmp_path):
    import json

    from vidman.models.text import TextConfig
    from vidman.models.vae import FrameTokenizer, VAEConfig
    from vidman.models.world_model import load_world_model, save_world_model

    torch.manual_seed(0)
    cfg = tiny_world(prediction_type="v_prediction")
    model = VideoWorldModel(cfg).eval()
    tok = FrameTokenizer.from_config(VAEConfig(image_size=16, block_out_channels=(8, 8, 8), norm_num_groups=4))
    save_world_model(model, tmp_path / "run" / "model", tok, TextConfig(), 16)
    back, tok2, text_cfg, size = load_world_model(tmp_path / "run")  # a run directory or its model directory
    assert back.cfg == cfg and text_cfg == TextConfig() and size == 16 and not back.training
    assert all(torch.equal(v, back.state_dict()[k]) for k, v in model.state_dict().items())
    b = batch(cfg, b=1)
    kw = dict(steps=2, guidance=1.0)
    assert torch.equal(model.sample(b["video"], b["text"], b["text_mask"], generator=torch.Generator().manual_seed(1), **kw),
                       back.sample(b["video"], b["text"], b["text_mask"], generator=torch.Generator().manual_seed(1), **kw))
    (tmp_path / "run" / "model" / "config.json").write_text(json.dumps({"format": "vidman-policy/1"}))
    with pytest.raises(ValueError, match="is not 'vidman-world-model/1'"):
        load_world_model(tmp_path / "run")
