"""What each policy of the README's headline table costs, measured in one run on one machine and one
dataset: seconds per training step (and per sample) and seconds per action chunk, side by side.

  act        LeRobot's ACT, built and trained as ``lerobot-train --policy.type=act`` builds it in
             experiments/lerobot_baselines/run.sh (``--policy.pretrained_backbone_weights=null``,
             batch 8, ``--num_workers=0``; LeRobot's defaults otherwise)
  diffusion  LeRobot's diffusion policy, the same way (and ``--policy.use_group_norm=true``); its chunk is
             timed at its default 100 DDPM steps and at the 10 the evaluation used
  vidman     vidman's ``finetune`` step: the quickstart's tiny stage 2 (corner + gripperPOV wrist camera,
             batch 32), on the quickstart's VAE (``--vae``) or an untrained one of its architecture
  bc         vidman's ``train_bc`` step: the quickstart's image BC (batch 32)

Each round runs every policy once, in turn, in a process of its own with ``--threads`` torch threads
(as benchmarks/equal_compute.py does), so that load on the machine hits all of them alike; a figure is
the median over every timed step (or chunk) of every round, and the ratios are against VidMan's step
and chunk of the same run. A worker builds its policy as its own trainer does (the LeRobot rows through
lerobot-train's own functions: ``make_train_eval_datasets``, ``make_policy``,
``make_pre_post_processors``, ``make_optimizer_and_scheduler``, ``make_dataloaders``, ``update_policy``;
the vidman rows through ``finetune`` and ``train_bc`` themselves, logging every step), trains
``--warmup`` untimed steps and then the timed ones, and then produces action chunks at batch 1 from the
dataset's frames: the LeRobot rows through the evaluation's adapter
(``lerobot_policy_vidman.vidman_eval.LeRobotPolicyForVidman``: preprocessor, ``reset``,
``select_action``, postprocessor; after a reset ``select_action`` computes a whole chunk), the vidman
rows through ``predict_action_chunk``. A LeRobot step is what lerobot-train's loop times as ``step_s``:
the DataLoader's next batch (video decoding, with no workers), the preprocessor, and ``update_policy``;
a vidman step is its trainer's (the batch gathered from the latent or frame cache, forward, backward,
clipping, AdamW, EMA). Set-up (datasets, latent caches, text encoder) is not counted.

    python benchmarks/policy_costs.py DATA [--vae VAE] [--rounds 3] [--steps 5] [--chunks 5] [--threads 1] \\
        [--steps-for diffusion=2] [--preload LIB] [--json OUT.json]

``--preload LIB`` times every policy twice a round, under the system allocator (glibc's malloc) and then
with LIB preloaded (``LD_PRELOAD``; for jemalloc with ``MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1``,
memory kept for reuse, unless MALLOC_CONF is set): rows NAME and NAME+LIB, and each LIB row's
``x_system``, its step and chunk against the same policy's under the system allocator. glibc hands
allocations above 32 MiB back to the kernel when they are freed, so a network whose activations are that
large takes fresh zero-filled pages on every step; the LeRobot rows record their page faults a step.

DATA is a LeRobot dataset written by vidman's collector (the quickstart's Q/data/target). The LeRobot
rows need lerobot (the environment of ``bash scripts/setup_env.sh lerobot``); ``--policies vidman,bc``
times vidman's rows anywhere.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("act", "diffusion", "vidman", "bc")
LEROBOT = ("act", "diffusion")
# what run.sh passes lerobot-train beyond the dataset: only the changes this offline machine forces
LEROBOT_ARGS = {"act": ["--policy.pretrained_backbone_weights=null"],
                "diffusion": ["--policy.pretrained_backbone_weights=null", "--policy.use_group_norm=true"]}
LEROBOT_BATCH = 8  # run.sh's --batch_size
DDPM_STEPS = (100, 10)  # diffusion's chunk: its default denoising steps, and the evaluation's (DIFFUSION_INFER_STEPS)
LABELS = {"act": "LeRobot `act`", "diffusion": "LeRobot `diffusion`", "vidman": "VidMan tiny stage 2",
          "bc": "vidman image BC"}
JEMALLOC_CONF = "dirty_decay_ms:-1,muzzy_decay_ms:-1"  # --preload jemalloc: never hand freed pages back to the kernel


# -- the data --------------------------------------------------------------------------------------

def train_episodes(root: str | Path) -> list[int]:
    """The episodes run.sh trains LeRobot's policies on: every 5th episode of each task is held out."""
    import pyarrow.parquet as pq

    meta = Path(root) / "meta" / "episodes"
    rows = sorted((r["episode_index"], r["tasks"][0]) for f in sorted(meta.rglob("*.parquet"))
                  for r in pq.read_table(f, columns=["episode_index", "tasks"]).to_pylist())
    count, keep = {}, []
    for ep, task in rows:
        count[task] = count.get(task, 0) + 1
        if count[task] % 5:
            keep.append(ep)
    return keep


def observations(root: str | Path, cameras: tuple[str, ...], n: int) -> list[dict]:
    """``n`` observations in vidman's format (uint8 HWC frames by camera, the state, the instruction):
    the first frames of the dataset's last episode, repeated if it is shorter."""
    from vidman.data.lerobot.meta import LeRobotMeta
    from vidman.data.lerobot.reader import decode_frames, read_columns

    meta = LeRobotMeta.load(root)
    ep = meta.total_episodes - 1
    frames = {c: decode_frames(meta, meta.camera_key(c), [ep]) for c in cameras}
    state = read_columns(meta, ["observation.state"], [ep])["observation.state"]
    task = meta.episodes[ep]["tasks"][0]
    return [{"images": {c: f[i % len(f)] for c, f in frames.items()}, "state": state[i % len(state)].astype("float32"),
             "instruction": task} for i in range(n)]


# -- timing ----------------------------------------------------------------------------------------

def step_seconds(metrics: str | Path) -> list[float]:
    """Each step's duration from a metrics.jsonl logged every step (its ``time``: seconds since training began)."""
    path = Path(metrics)
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    steps = [r["step"] for r in rows]
    if not steps or steps != list(range(1, len(steps) + 1)):
        raise ValueError(f"{path}: expected a row for every step from 1, got steps {steps[:5]}")
    times = [0.0] + [r["time"] for r in rows]
    return [b - a for a, b in zip(times, times[1:])]


def chunk_seconds(produce, obs: list[dict], n: int) -> list[float]:
    """Seconds of ``n`` calls of ``produce(obs)`` (one action chunk each) after one untimed call."""
    produce(obs[0])
    out = []
    for i in range(n):
        t = time.perf_counter()
        produce(obs[(i + 1) % len(obs)])
        out.append(time.perf_counter() - t)
    return out


@dataclasses.dataclass
class Job:
    """One timed run of one policy (what a worker process is given as JSON)."""

    policy: str
    data: str
    out: str  # the worker writes its figures here (JSON)
    steps: int  # timed training steps
    warmup: int  # untimed training steps before them
    chunks: int  # timed action chunks (diffusion: at 10 DDPM steps)
    ddpm_chunks: int = 1  # diffusion's timed chunks at its default 100 DDPM steps
    batch_size: int = 32  # vidman's rows; LeRobot's train at run.sh's 8
    vae: str | None = None  # vidman's stage 2: the VAE directory
    threads: int = 1


def worker(job: Job) -> dict:
    """Build, train and query one policy; write and return {"step_s", "chunk_s", "params", "batch_size", ...}."""
    import torch

    torch.set_num_threads(job.threads)
    with tempfile.TemporaryDirectory() as tmp:
        res = (lerobot_worker if job.policy in LEROBOT else vidman_worker)(job, Path(tmp))
    Path(job.out).write_text(json.dumps(res))
    return res


def _every_step(module, steps: int):
    """Make ``module.train`` (vidman's trainer, as ``finetune`` / ``train_bc`` call it) log every step and
    checkpoint only at the end; returns the original to put back."""
    real = module.train

    def train(model, data, cfg, run_dir, **kw):
        return real(model, data, dataclasses.replace(cfg, steps=steps, log_every=1, ckpt_every=steps), run_dir, **kw)

    module.train = train
    return real


def vidman_worker(job: Job, tmp: Path) -> dict:
    """The quickstart's tiny stage 2 (``finetune`` from scratch on the VAE: the network a stage-1 run
    gives it too) or its image BC (``train_bc``), at ``job.batch_size``; chunks by ``predict_action_chunk``."""
    from vidman.models.policy import load_policy
    from vidman.pipelines.ablate import VARIANTS, bc_config
    from vidman.pipelines.quickstart import profile, stage_configs
    from vidman.training import bc, stages

    prof, steps = profile("quick"), job.warmup + job.steps
    out = tmp / job.policy
    if job.policy == "vidman":
        if not job.vae:
            raise ValueError("the vidman row needs a VAE directory (Job.vae)")
        cfg = dataclasses.replace(stage_configs(prof)["stage2_scratch"], steps=steps, batch_size=job.batch_size)
        real = _every_step(stages, steps)
        try:
            stages.finetune([job.data], out, cfg, vae=job.vae, progress=False)
        finally:
            stages.train = real
    else:
        cfg = dataclasses.replace(bc_config(VARIANTS["vidman"], prof, 0, steps=steps), batch_size=job.batch_size)
        real = _every_step(bc, steps)
        try:
            bc.train_bc([job.data], out, cfg, progress=False)
        finally:
            bc.train = real
    policy = load_policy(out / "model")
    history = policy.new_history()
    obs = observations(job.data, tuple(policy.metadata["cameras"]), job.chunks + 1)
    chunk = chunk_seconds(lambda o: policy.predict_action_chunk(o, history), obs, job.chunks)
    return {"step_s": step_seconds(out / "metrics.jsonl")[job.warmup:], "chunk_s": {"default": chunk},
            "params": sum(p.numel() for p in policy.net.parameters()), "batch_size": job.batch_size,
            **({"vae_params": sum(p.numel() for p in policy.tokenizer.parameters())} if job.policy == "vidman" else {})}


def lerobot_train_config(policy: str, data: str, out: Path):
    """The TrainPipelineConfig run.sh's ``lerobot-train`` command line gives (parsed by draccus, as lerobot-train parses it)."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    args = [f"--policy.type={policy}", *LEROBOT_ARGS[policy], "--policy.device=cpu", "--policy.push_to_hub=false",
            "--dataset.repo_id=local/policy_costs", f"--dataset.root={data}",
            f"--dataset.episodes={json.dumps(train_episodes(data)).replace(' ', '')}", "--seed=0",
            f"--batch_size={LEROBOT_BATCH}", "--num_workers=0", f"--output_dir={out}", "--trackio.enable=false"]
    cfg = draccus.parse(config_class=TrainPipelineConfig, args=args)
    cfg.validate()
    return cfg, args


def lerobot_worker(job: Job, tmp: Path) -> dict:
    """LeRobot's act or diffusion, set up by lerobot-train's own functions in its order, trained by its
    loop's body, then queried through the evaluation's adapter."""
    import torch
    from lerobot.datasets import make_train_eval_datasets
    from lerobot.distributed import ParallelDims, make_accelerator
    from lerobot.optim import make_optimizer_and_scheduler
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_train import _preprocess_dataset_batch, make_dataloaders, update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
    from lerobot.utils.random_utils import set_seed
    from lerobot.utils.utils import cycle

    sys.path.insert(0, str(ROOT / "lerobot_plugin"))  # the evaluation's adapter, from this checkout
    from lerobot_policy_vidman.vidman_eval import LeRobotPolicyForVidman
    from lerobot_policy_vidman.configuration_vidman import IMAGE_PREFIX

    cfg, _ = lerobot_train_config(job.policy, job.data, tmp / "train")
    accelerator = make_accelerator(cfg)
    parallel = ParallelDims.from_config(cfg.parallelism, accelerator.num_processes, accelerator.device.type)
    set_seed(cfg.seed, accelerator=accelerator)
    dataset, eval_dataset = make_train_eval_datasets(cfg)
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta, rename_map=cfg.rename_map)
    pre, post = make_pre_post_processors(policy_cfg=cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer, scheduler = make_optimizer_and_scheduler(cfg, policy)
    loader, _ = make_dataloaders(cfg, dataset, eval_dataset, 0, parallel)
    policy, optimizer, loader, scheduler = accelerator.prepare(policy, optimizer, loader, scheduler)
    meters = {k: AverageMeter(k, ":.3f") for k in ("loss", "grad_norm", "lr", "update_s")}
    tracker = MetricsTracker(cfg.batch_size, dataset.num_frames, dataset.num_episodes, meters)
    it, step_s, data_s, faults = cycle(loader), [], [], []
    policy.train()
    for i in range(job.warmup + job.steps):  # lerobot-train's loop body: next batch, preprocess, update
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        batch = _preprocess_dataset_batch(batch, dataset.meta.camera_keys, cfg.rename_map, pre)
        tracker, _ = update_policy(tracker, policy, batch, optimizer, cfg.optimizer.grad_clip_norm,
                                   accelerator=accelerator, lr_scheduler=scheduler)
        if i >= job.warmup:
            step_s.append(time.perf_counter() - t0)
            data_s.append(t1 - t0)
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    policy = accelerator.unwrap_model(policy).eval()
    adapter = LeRobotPolicyForVidman.__new__(LeRobotPolicyForVidman)  # its from_pretrained without a save
    adapter.policy, adapter.pre, adapter.post = policy, pre, post
    adapter.cameras = tuple(k.removeprefix(IMAGE_PREFIX) for k in cfg.policy.image_features)
    adapter.has_state = cfg.policy.robot_state_feature is not None

    def produce(o):  # one whole chunk: select_action on empty queues predicts one
        adapter.reset()
        return adapter.select_action(o)

    obs = observations(job.data, adapter.cameras, job.chunks + 1)
    chunks = {}
    if job.policy == "diffusion":
        for n, calls in ((DDPM_STEPS[1], job.chunks), (DDPM_STEPS[0], job.ddpm_chunks)):  # the cheap one warms up
            policy.diffusion.num_inference_steps = n
            chunks[f"ddpm{n}"] = chunk_seconds(produce, obs, calls) if calls else []
    else:
        chunks["default"] = chunk_seconds(produce, obs, job.chunks)
    return {"step_s": step_s, "data_s": data_s, "faults": faults, "chunk_s": chunks, "batch_size": cfg.batch_size,
            "video_backend": str(getattr(dataset, "video_backend", None)),
            "params": sum(p.numel() for p in policy.parameters()),
            "chunk_actions": int(getattr(cfg.policy, "n_action_steps", 0) or 0),
            "horizon": int(getattr(cfg.policy, "chunk_size", 0) or getattr(cfg.policy, "horizon", 0) or 0)}


# -- the run ---------------------------------------------------------------------------------------

def default_vae(path: Path, image_size: int = 64) -> Path:
    """An untrained VAE of the quickstart's architecture (``vidman train-vae``'s defaults): a step and a
    chunk cost what they cost on a trained one."""
    import torch

    from vidman.models.vae import FrameTokenizer, VAEConfig

    torch.manual_seed(0)
    FrameTokenizer.from_config(VAEConfig(image_size=image_size)).save_pretrained(path)
    return path


def run_job(job: Job, in_process: bool, env: dict) -> dict:
    if in_process:
        return worker(job)
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(dataclasses.asdict(job))],
                   env=env, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return json.loads(Path(job.out).read_text())


def preload_env(env: dict, lib: str) -> dict:
    """``env`` with ``lib`` preloaded into the worker (LD_PRELOAD, ahead of any preload already there); for
    jemalloc, MALLOC_CONF keeps freed memory for reuse unless it is set already."""
    out = {**env, "LD_PRELOAD": " ".join(x for x in (lib, env.get("LD_PRELOAD", "")) if x)}
    if "jemalloc" in Path(lib).name:
        out.setdefault("MALLOC_CONF", JEMALLOC_CONF)
    return out


def row_name(policy: str, lib: str | None) -> str:
    """A row's key: the policy, and ``+LIB`` (the library's file name) when LIB was preloaded."""
    return f"{policy}+{Path(lib).name}" if lib else policy


def row_label(name: str) -> str:
    policy, _, lib = name.partition("+")
    return LABELS[policy] + (f", {lib}" if lib else "")


def summarise(rounds: list[dict[str, dict]]) -> dict:
    """Per row (a policy, or a policy with a preloaded allocator): every round's figures pooled, their
    medians, seconds per sample, the ratios to VidMan's step and chunk under the system allocator (when
    VidMan was timed), and a preloaded row's ratios to its own policy under the system allocator."""
    rows = {}
    for name in dict.fromkeys(k for r in rounds for k in r):
        got = [r[name] for r in rounds if name in r]
        steps = [s for g in got for s in g["step_s"]]
        chunks = {k: [s for g in got for s in g["chunk_s"][k]] for k in got[0]["chunk_s"]}
        med = statistics.median(steps)
        rows[name] = {"batch_size": got[0]["batch_size"], "params": got[0]["params"], "step_s": med,
                      "sample_s": med / got[0]["batch_size"], "steps": steps,
                      "chunk_s": {k: statistics.median(v) for k, v in chunks.items() if v}, "chunks": chunks}
        for key in ("data_s", "faults"):
            if key in got[0]:
                rows[name][key] = statistics.median([s for g in got for s in g[key]])
    if "vidman" in rows:
        v = rows["vidman"]
        for r in rows.values():
            r["step_x_vidman"] = r["step_s"] / v["step_s"]
            r["sample_x_vidman"] = r["sample_s"] / v["sample_s"]
            r["chunk_x_vidman"] = {k: c / v["chunk_s"]["default"] for k, c in r["chunk_s"].items()}
    for name, r in rows.items():
        base = rows.get(name.partition("+")[0])
        if "+" in name and base:
            r["x_system"] = {"step": r["step_s"] / base["step_s"],
                             "chunk": {k: c / base["chunk_s"][k] for k, c in r["chunk_s"].items() if k in base["chunk_s"]}}
    return rows


def _fmt_s(s: float) -> str:
    return f"{s * 1000:.1f} ms" if s < 1 else f"{s:.2f} s"


def markdown(rows: dict) -> str:
    """The table: parameters, a step at its batch, a sample, a chunk, and each against VidMan's."""
    x = lambda r, k: f" ({r[k]:.1f}x)" if k in r else ""  # noqa: E731
    faults = any("faults" in r for r in rows.values())
    preloaded = any("x_system" in r for r in rows.values())
    lines = ["| policy | parameters | a training step (batch) | a sample | an action chunk |" + (" page faults a step |" if faults else "")
             + (" step / chunk against the system allocator |" if preloaded else ""),
             "|---|---|---|---|---|" + ("---|" if faults else "") + ("---|" if preloaded else "")]
    for name, r in rows.items():
        vs = ""
        if preloaded:
            xs = r.get("x_system")
            vs = (f" {xs['step']:.2f}x / " + "; ".join(f"{c:.2f}x" for c in xs["chunk"].values()) + " |") if xs else " |"
        chunks = []
        for k, c in r["chunk_s"].items():
            label = {"default": "", "ddpm100": " at 100 DDPM steps", "ddpm10": " at 10 DDPM steps"}[k]
            ratio = f" ({r['chunk_x_vidman'][k]:.1f}x)" if "chunk_x_vidman" in r else ""
            chunks.append(f"{_fmt_s(c)}{label}{ratio}")
        lines.append(f"| {row_label(name)} | {r['params'] / 1e6:.1f}M | {_fmt_s(r['step_s'])} ({r['batch_size']}){x(r, 'step_x_vidman')} "
                     f"| {_fmt_s(r['sample_s'])}{x(r, 'sample_x_vidman')} | {'; '.join(chunks)} |"
                     + (f" {r['faults']:,.0f} |" if "faults" in r else " |" if faults else "") + vs)
    return "\n".join(lines)


def machine() -> dict:
    from vidman.pipelines.ablate import machine_info

    return {**machine_info(), "loadavg_at_start": list(os.getloadavg())}


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("lerobot", "vidman", "diffusers", "transformers"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _steps_for(items: list[str], ap) -> dict[str, int]:
    out = {}
    for item in items:
        name, _, n = item.partition("=")
        if name not in POLICIES or not n.isdigit() or int(n) < 1:
            ap.error(f"--steps-for {item!r}: expected POLICY=N with POLICY one of {', '.join(POLICIES)} and N >= 1")
        out[name] = int(n)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="a LeRobot dataset written by vidman's collector (the quickstart's Q/data/target)")
    ap.add_argument("--policies", default=",".join(POLICIES), help=f"which to time, in this order each round (default {','.join(POLICIES)})")
    ap.add_argument("--vae", default=None, help="VidMan's VAE directory (the quickstart's Q/vae; default: an untrained one of its architecture)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of every policy in turn")
    ap.add_argument("--steps", type=int, default=5, help="timed training steps of each policy a round")
    ap.add_argument("--steps-for", action="append", default=[], metavar="POLICY=N",
                    help="another step count for one policy (e.g. diffusion=2: its step is ~100x VidMan's)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed training steps before the timed ones")
    ap.add_argument("--chunks", type=int, default=5, help="timed action chunks of each policy a round (diffusion: at 10 DDPM steps)")
    ap.add_argument("--ddpm-chunks", type=int, default=1, help="diffusion's timed chunks at 100 DDPM steps a round (~40 s each)")
    ap.add_argument("--batch-size", type=int, default=32, help="vidman's rows' batch (the quickstart's 32); LeRobot's stay at run.sh's 8")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of each worker process")
    ap.add_argument("--load", default=None, help="what else ran on the machine meanwhile (recorded as given)")
    ap.add_argument("--json", default=None, help="write the record (commit, command, machine, every timing) here")
    ap.add_argument("--in-process", action="store_true", help="run the workers in this process (tests; no isolation)")
    ap.add_argument("--preload", default=None, metavar="LIB",
                    help="also time every policy with LIB preloaded (an allocator such as libjemalloc.so.2), after it under the system allocator")
    a = ap.parse_args(argv)
    names = [p for p in a.policies.split(",") if p]
    bad = [p for p in names if p not in POLICIES]
    if bad or not names:
        ap.error(f"--policies: unknown {bad}; choose from {', '.join(POLICIES)}")
    if min(a.rounds, a.steps, a.chunks) < 1 or a.warmup < 0 or a.ddpm_chunks < 0:
        ap.error("--rounds, --steps and --chunks must be >= 1, --warmup and --ddpm-chunks >= 0")
    if a.preload and a.in_process:
        ap.error("--preload needs worker processes (LD_PRELOAD takes effect at a process's start); drop --in-process")
    if a.preload and not Path(a.preload).is_file():
        ap.error(f"--preload {a.preload}: no such file (the library's path, e.g. /usr/lib/x86_64-linux-gnu/libjemalloc.so.2 "
                 "from Debian's libjemalloc2)")
    steps = {n: a.steps for n in names} | _steps_for(a.steps_for, ap)
    libs = [None] + ([a.preload] if a.preload else [])  # None: the system allocator
    env = {**os.environ, "OMP_NUM_THREADS": str(a.threads), "MKL_NUM_THREADS": str(a.threads)}
    from vidman.runs import code_version

    record = {"commit": code_version(), "command": "python benchmarks/policy_costs.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
              "machine": machine(), "versions": _versions(), "threads": a.threads, "load": a.load,
              "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "policies": names, "warmup": a.warmup, "steps": steps,
              "chunks": a.chunks, "ddpm_chunks": a.ddpm_chunks, "vae": "given" if a.vae else "untrained, the quickstart's architecture",
              "allocators": [lib or "system" for lib in libs],
              **({"malloc_conf": preload_env(env, a.preload).get("MALLOC_CONF")} if a.preload else {})}
    t_start = time.time()
    rounds: list[dict[str, dict]] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        vae = a.vae or (str(default_vae(tmp / "vae")) if "vidman" in names else None)
        env.setdefault("VIDMAN_CACHE", str(tmp / "cache"))  # the untrained VAE's latents go with the run
        for i in range(a.rounds):
            rounds.append({})
            for name, lib in ((n, lib) for n in names for lib in libs):
                key = row_name(name, lib)
                job = Job(name, str(Path(a.data).resolve()), str(tmp / f"{key}-{i}.json"), steps[name], a.warmup,
                          a.chunks, a.ddpm_chunks, a.batch_size, vae, a.threads)
                t = time.time()
                rounds[-1][key] = res = run_job(job, a.in_process, preload_env(env, lib) if lib else env)
                print(f"round {i}: {key} {statistics.median(res['step_s']):.3f} s/step, chunk "
                      + ", ".join(f"{k} {statistics.median(v):.4f} s" for k, v in res["chunk_s"].items() if v)
                      + f" ({time.time() - t:.0f} s)", flush=True)
    rows = summarise(rounds)
    record |= {"seconds": time.time() - t_start, "loadavg_at_end": list(os.getloadavg()),
               "rows": rows, "rounds": rounds}
    print(f"\npolicy costs, {a.threads} thread(s), {a.rounds} alternating rounds, commit {record['commit']}"
          + (f", load: {a.load}" if a.load else ""))
    print(markdown(rows))
    print(f"reproduce: {record['command']}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(record, indent=1))
    return record


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:  # one timed run (run_job)
        worker(Job(**json.loads(sys.argv[2])))
    else:
        main()
