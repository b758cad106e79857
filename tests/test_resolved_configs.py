"""What each entry point resolves, recorded: the run.json config every stage writes (its TrainConfig,
world model, policy and text encoder) and the VAE's training settings, for the quickstart and ablate
profiles and the README's CLI examples.

A run directory refuses to resume under other settings (``refuse_other_settings``), so these records
are the behaviour a refactor of the configuration must keep. The stages run up to the point where
run.json is written, on a tiny dataset, with the VAE, the text encoder and the latent cache faked;
nothing trains. ``tests/fixtures/resolved_configs.json`` was recorded from the code before stage
configs became dataclasses; ``VIDMAN_RECORD_RESOLVED=1`` rewrites it (only for an intended change).
"""
import json
import os
import shutil
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers.lerobot_fixtures import write_tiny_dataset

GOLDEN = Path(__file__).parent / "fixtures" / "resolved_configs.json"


class _Written(Exception):
    """Raised in place of writing run.json: the stage has resolved everything by then."""


class _FakeTokenizer:
    def __init__(self, path=None):
        self.path = path

    def encode(self, x):  # an 8x VAE with 4 latent channels
        return torch.zeros(x.shape[0], 4, x.shape[-2] // 8, x.shape[-1] // 8)


class _FakeText:
    def __init__(self, cfg=None):
        self.cfg = cfg

    def encode(self, texts):
        return torch.zeros(len(texts), 8, 32), torch.ones(len(texts), 8, dtype=torch.bool)


class _Recorder:
    """Patches the stages' heavy parts and records what each stage would write."""

    def __init__(self, root: Path, monkeypatch):
        self.root, self.records, self.worlds = root, {}, {}
        from vidman.config import to_dict
        from vidman.models import text as text_mod
        from vidman.models import vae as vae_mod
        from vidman.training import stages
        from vidman.training import vae as train_vae_mod

        self.to_dict = to_dict
        real_pretrain, real_finetune = stages.pretrain, stages.finetune
        monkeypatch.setattr(vae_mod.FrameTokenizer, "from_pretrained", staticmethod(lambda p, *a, **k: _FakeTokenizer(p)))
        monkeypatch.setattr(text_mod, "TextEncoder", _FakeText)
        monkeypatch.setattr(stages, "encode_datasets", self._encode)
        monkeypatch.setattr(stages, "split_episodes", lambda enc, every: (np.arange(2), np.arange(2, 3)))
        monkeypatch.setattr(stages, "WindowSource", lambda *a, **k: None)
        monkeypatch.setattr(stages, "_residual_scale", lambda *a, **k: 0.5)
        monkeypatch.setattr(stages, "action_stats", lambda *a, **k: {})
        monkeypatch.setattr(stages, "per_dataset_stats", lambda *a, **k: {})
        monkeypatch.setattr(stages, "Normalizer", lambda *a, **k: None)
        monkeypatch.setattr(stages, "load_world_model", self._load_world)
        monkeypatch.setattr(stages, "write_run_json", self._write_run_json)
        monkeypatch.setattr(train_vae_mod, "train_vae", self._train_vae)
        monkeypatch.setattr(stages, "pretrain", self._stop_at_run_json(real_pretrain))
        monkeypatch.setattr(stages, "finetune", self._stop_at_run_json(real_finetune))
        from vidman.training import bc

        monkeypatch.setattr(bc, "load_frame_data", self._load_frames)
        monkeypatch.setattr(bc, "split_episodes", lambda enc, every: (np.arange(2), np.arange(2, 3)))
        monkeypatch.setattr(bc, "action_stats", lambda *a, **k: {})
        monkeypatch.setattr(bc, "Normalizer", lambda *a, **k: None)
        monkeypatch.setattr(bc, "PixelSource", lambda *a, **k: types.SimpleNamespace(text=torch.zeros(1, 32)))
        monkeypatch.setattr(bc, "train", self._probe)
        monkeypatch.setattr(bc, "train_bc", self._stop_at_run_json(bc.train_bc))
        self._encoded = None

    def rel(self, p) -> str:
        p = Path(p).resolve()
        return str(p.relative_to(self.root)) if p.is_relative_to(self.root) else str(p)

    def _stop_at_run_json(self, fn):
        def run(*a, **k):
            out = k.get("out", a[1] if len(a) > 1 else None)
            try:
                fn(*a, **k)
            except _Written:
                pass
            return Path(out)
        return run

    def _encode(self, data, cameras, tokenizer, text, image_size, **kw):
        self._encoded = {"cameras": list(cameras), "image_size": image_size, "with_actions": kw.get("with_actions", True),
                         "latent_dtype": kw.get("latent_dtype", "float32"), "camera_maps": kw.get("camera_maps"),
                         "vae": self.rel(tokenizer.path)}
        return types.SimpleNamespace(frames_of=lambda eps: np.arange(4), has_state=True, state=torch.zeros(1, 4),
                                     action=torch.zeros(1, 4))

    @staticmethod
    def _probe(model, source, cfg, out, **kw):  # the timing probe of a wall-clock budget: 2 s
        Path(out).mkdir(parents=True, exist_ok=True)
        return {"seconds": 2.0}

    def _load_frames(self, roots, cameras, image_size, text):
        self._encoded = {"cameras": list(cameras), "image_size": image_size}
        return types.SimpleNamespace(frames_of=lambda eps: np.arange(4), state=torch.zeros(1, 4), action=torch.zeros(1, 4))

    def _load_world(self, init):
        from vidman.config import from_dict
        from vidman.models.text import TextConfig
        from vidman.models.world_model import WorldModelConfig

        rec = self.worlds[self.rel(init)]
        world = types.SimpleNamespace(cfg=from_dict(WorldModelConfig, rec["world"]), state_dict=dict)
        return world, _FakeTokenizer(self.root / rec["vae"]), from_dict(TextConfig, rec["text"]), rec["image_size"]

    def _write_run_json(self, out, stage, config, data, init=None, **extra):
        rec = {"stage": stage, "config": json.loads(json.dumps(config)), "data": [self.rel(d) for d in data],
               "init": self.rel(init) if init else None, "encode": self._encoded,
               **{k: (self.rel(v) if k == "vae" else v) for k, v in extra.items()}}
        self.records[self.rel(out)] = rec
        if stage == "stage1":
            self.worlds[self.rel(out)] = {"world": config["world"], "text": config["text"],
                                          "image_size": config["image_size"], "vae": rec["vae"]}
        raise _Written

    def _train_vae(self, frames, cfg, out, train, **kw):
        budget = {"steps": train.steps, "batch_size": train.batch_size, "lr": train.lr, "seed": train.seed}
        self.records[self.rel(out)] = {"stage": "vae", "config": json.loads(json.dumps(self.to_dict(cfg))),
                                       "frames": list(np.asarray(frames).shape), **budget, **kw}
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "vidman_vae.json").write_text("{}")
        return {"psnr_val": 0.0}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny")


@pytest.fixture
def recorder(tmp_path, monkeypatch, tiny):
    from vidman.sim import collect

    root = (tmp_path / "w").resolve()
    root.mkdir()

    def fake_collect(cfg, out, **kw):
        shutil.copytree(tiny, out, dirs_exist_ok=True)
        return {"tasks": list(cfg.tasks), "episodes": cfg.episodes_per_task, "cameras": list(cfg.cameras),
                "size": cfg.size, "seed": cfg.seed, "workers": cfg.workers, "max_steps": cfg.max_steps}

    monkeypatch.setattr(collect, "collect_metaworld", fake_collect)
    from vidman.evaluation import report, runs

    fake_eval = lambda *a, **k: {"mean_success": 0.0, "tasks": {}}  # noqa: E731
    monkeypatch.setattr(runs, "eval_metaworld", fake_eval)
    monkeypatch.setattr(runs, "eval_offline", lambda *a, **k: {"mse": 0.0, "baseline_mean_action": {}})
    monkeypatch.setattr(runs, "predict_video", lambda *a, **k: {"psnr": 0.0, "psnr_copy_last_frame": 0.0})
    monkeypatch.setattr(report, "build_report", lambda run, **k: Path(run) / "report.html")
    monkeypatch.chdir(root)
    return _Recorder(root, monkeypatch)


def _golden(name: str, got: dict):
    all_ = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    if os.environ.get("VIDMAN_RECORD_RESOLVED"):
        all_[name] = got
        GOLDEN.write_text(json.dumps(dict(sorted(all_.items())), indent=1, sort_keys=True) + "\n")
        return
    assert name in all_, f"no record for {name} in {GOLDEN}"
    want = all_[name]
    assert sorted(got) == sorted(want)
    for run in want:
        assert got[run] == want[run], run


@pytest.mark.parametrize("budget", ["smoke", "quick", "full", "gpu"])
def test_quickstart_resolves_as_recorded(recorder, budget):
    from vidman.pipelines import quickstart

    quickstart.quickstart(str(recorder.root / "q"), budget, workers=1, baseline=True)
    _golden(f"quickstart/{budget}", recorder.records)


@pytest.mark.parametrize("budget", ["ablate", "ablate-cpu", "ablate-smoke", "ablate-gpu"])
def test_ablate_resolves_as_recorded(recorder, budget, monkeypatch):
    """Every variant, the image BC baseline (on VidMan's wall-clock, here 2 s) included."""
    from vidman.pipelines import ablate
    from vidman.training import stages

    monkeypatch.setattr(ablate, "pretrain", stages.pretrain)
    monkeypatch.setattr(ablate, "finetune", stages.finetune)
    from vidman.evaluation import runs

    for name in ("eval_metaworld", "eval_offline"):
        monkeypatch.setattr(ablate, name, getattr(runs, name))
    monkeypatch.setattr(ablate, "_train_seconds", lambda run: 1.0)
    monkeypatch.setattr(ablate, "write_results", lambda out, results: None)
    ablate.ablate(str(recorder.root / "a"), budget, None, seeds=1, workers=1)
    _golden(f"ablate/{budget}", recorder.records)


def _readme_commands() -> list[str]:
    import re

    text = (Path(__file__).parents[1] / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    return [line.split("#")[0].split() for b in blocks for line in b.splitlines() if line.startswith("vidman ")]


# The README's training commands, then other flags of the same commands, run in this order (later
# commands read earlier ones' outputs: Q is a quickstart output, DS a user dataset).
CLI_COMMANDS = [
    *[" ".join(c[1:]) for c in _readme_commands() if c[1] in ("train-vae", "pretrain", "finetune", "train-bc")],
    "pretrain --data DS --out s1b --cameras image --history 1 --future 1 --interval 2 --prediction-type sample "
    "--no-residual --loss-frames all --grad-accum 2 --latent-dtype float16 --batch-size 8 --seed 3 --ckpt-every 7 "
    "--val-every 0 --preset small --steps 11",
    "finetune --data DS --out s2b --init s1 --gate-init 0 --schedule inverse_sqrt --no-head-state --wrist-history "
    "--keep-checkpoints 5 --variant no_adapter --future-input zeros --freeze-backbone --head-prediction epsilon "
    "--wrist-cameras wrist --steps 9 --batch-size 6 --grad-accum 3",
    "finetune --data DS --out s2c --vae DS/vae --cameras image --history 1 --chunk 6 --preset paper",
    "finetune --data DS --out s2d --init s1 --config paper/stage2",
    "pretrain --data DS --out s1c --config paper/stage1 --steps 50",
    "train-vae --data DS --out vae2 --cameras image --image-size 32 --latent-channels 8 --block-out 8,16,32 --lr 1e-3",
    "train-bc --data DS --out bc1 --steps 5 --cameras image --wrist-cameras wrist --history 1 --chunk 6 --model tiny "
    "--image-size 32 --shift-views 2 --shift-pad 3 --seed 4",
    "train-bc --data DS --out bc2 --seconds 30 --cameras image --wrist-cameras wrist",
    "finetune --data DS --out s2e --init s1 --wrist-cameras wrist --wrist-token-grid 8 --shift-views 2",
    "pretrain --data DS --out s1d --cameras image --shift-views 3 --shift-pad 2 --steps 4",
]


def test_cli_resolves_as_recorded(recorder, tiny):
    from vidman.cli import main

    for d in ("Q/data/target", "Q/data/pretrain"):
        shutil.copytree(tiny, recorder.root / d)
    shutil.copytree(Path(__file__).parent / "fixtures" / "lerobot" / "v30_image_wrist", recorder.root / "DS")
    for argv in CLI_COMMANDS:
        assert main(argv.split()) == 0, argv
    _golden("cli", recorder.records)
