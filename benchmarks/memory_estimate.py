"""Per-GPU memory of paper-preset training: computed model state plus activations measured on the CPU.

Static state per GPU under DDP (every GPU holds all of it), in bytes per trainable parameter:
fp32 master weights 4 + fp32 gradients 4 + AdamW's two fp32 moments 8 + the fp32 EMA 4 = 20
(frozen parameters: 4). Activations are measured, not modelled: one forward of the preset at batch 1
under bf16 autocast on this CPU, summing the bytes of every tensor autograd saves for backward
(each storage once), with and without activation checkpointing per STDiT block (with it: plus the
blocks' inputs, which the checkpoint keeps, and one block's activations rebuilt in backward). They scale
linearly with the per-GPU micro-batch; backward's transient peak is not included, hence the
headroom (``HEADROOM``) before a card counts as fitting.

Under FSDP (``--fsdp``) the static state is sharded: ``fsdp_static_bytes`` is 1/P of it plus the
units FSDP gathers whole while they run (computed from the wrap policy, not measured on a GPU).

    .venv/bin/python benchmarks/memory_estimate.py [--batches 1,8,16,24,48] [--processes 8] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

import stage1_step  # the sibling benchmark scripts: this folder is sys.path[0] when a script of it runs
import stage2_step

GB = 1e9
CARDS = (24, 40, 80)
HEADROOM = 0.8  # fit = estimate <= 80% of the card (CUDA context, allocator fragmentation, backward peaks)


def activation_bytes(model: torch.nn.Module, batch: dict) -> tuple[int, int, int]:
    """(bytes autograd keeps for backward during one bf16-autocast forward, each storage once;
    bytes of the STDiT blocks' input tensors; number of blocks)."""
    seen: dict[int, int] = {}
    inputs = []

    def pack(t: torch.Tensor):
        if isinstance(t, torch.nn.Parameter) or t.requires_grad and t.is_leaf:
            return t  # a weight: counted in the static state
        s = t.untyped_storage()
        seen[s.data_ptr()] = s.nbytes()
        return t

    blocks = [m for m in model.modules() if type(m).__name__ == "STDiTBlock"]
    hooks = [b.register_forward_pre_hook(lambda m, args: inputs.append(args[0].untyped_storage().nbytes())) for b in blocks]
    model.train()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = model(batch)
    del loss
    for h in hooks:
        h.remove()
    return sum(seen.values()), sum(inputs), len(blocks)


def stage_models(checkpointing: bool):
    """(name, model, trainable params, total params, batch of 1) for paper stage 1 and stage 2."""
    from vidman.config import WindowConfig
    from vidman.models.vidman import VidManNet
    from vidman.models.world_model import VideoWorldModel
    from vidman.data.windows import WindowSource
    from vidman.training.presets import run_preset
    from vidman.training.stages import world_config_for

    p = run_preset("paper")
    window = WindowConfig()
    lat, text = (4, p.image_size // 8, p.image_size // 8), stage1_step.text_shape("paper")
    wcfg = world_config_for(window, p, lat, text)
    wcfg = dataclasses.replace(wcfg, stdit=dataclasses.replace(wcfg.stdit, grad_checkpointing=checkpointing))
    world = VideoWorldModel(wcfg)
    src = WindowSource(stage1_step.synthetic_data(lat, frames=400, text=text), window, with_actions=False)
    n = sum(q.numel() for q in world.parameters())
    yield "stage 1", world, n, n, src.batch(np.array([150]))
    del world
    w2 = WindowConfig(wrist_cameras=("gripperPOV",))
    pcfg, data, normalizer = stage2_step.synthetic_stage2("paper", w2)
    pcfg.world = dataclasses.replace(pcfg.world, stdit=dataclasses.replace(pcfg.world.stdit, grad_checkpointing=checkpointing))
    net = VidManNet(pcfg)
    trainable = sum(q.numel() for _, q in net.trainable_parameters())
    src = WindowSource(data, w2, normalizer=normalizer)
    yield "stage 2", net, trainable, sum(q.numel() for q in net.parameters()), src.batch(np.array([150]))


def fsdp_static_bytes(model: torch.nn.Module, static: float, processes: int) -> float:
    """Static bytes per GPU under TrainConfig.fsdp over ``processes`` GPUs: 1/P of the state, plus the
    fp32 weights and gradients (8 B per parameter) of what is gathered whole at once: the root unit
    (embedders, final layer, action head: FSDP keeps the root gathered through the step) and two
    block/adapter units (the one running and the one prefetched)."""
    from vidman.training.fsdp import fsdp_units

    units = [sum(q.numel() for q in u.parameters()) for u in fsdp_units(model)]
    root = sum(q.numel() for q in model.parameters()) - sum(units)
    return static / processes + 8 * (root + 2 * max(units, default=0))


def attention_as_on_cuda() -> None:
    """vidman computes bf16 attention in fp32 on the CPU (torch's bf16 CPU kernel is slow), which would
    count fp32 copies a GPU never makes: measure with plain bf16 scaled_dot_product_attention."""
    import torch.nn.functional as F

    import vidman.models.adapter as adapter
    import vidman.models.stdit as stdit

    def sdpa(q, k, v, attn_mask=None, dropout_p=0.0):
        return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p)

    stdit.attention = adapter.attention = sdpa


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,8,16,24,48")
    ap.add_argument("--processes", type=int, default=8, help="GPUs the FSDP column shards over")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.manual_seed(0)
    attention_as_on_cuda()
    batches = [int(b) for b in a.batches.split(",")]
    rows, stored = [], {}
    for ckpt in (False, True):
        for name, model, trainable, total, batch in stage_models(ckpt):
            act, block_inputs, depth = activation_bytes(model, batch)
            if ckpt:
                # torch's non-reentrant checkpoint keeps each block's input outside autograd's saved
                # tensors, and backward rebuilds one block's activations at a time: add both
                act += block_inputs + stored[name] / depth
            else:
                stored[name] = act
            static = 20 * trainable + 4 * (total - trainable)
            rows.append({"stage": name, "grad_checkpointing": ckpt, "params_M": total / 1e6, "trainable_M": trainable / 1e6,
                         "static_GB": static / GB, "activations_GB_per_sample": act / GB,
                         "static_GB_fsdp": fsdp_static_bytes(model, static, a.processes) / GB,
                         "per_gpu_GB": {b: (static + b * act) / GB for b in batches}})
    print("paper preset, per-GPU memory under DDP (static: 20 B per trainable parameter, 4 per frozen; "
          "activations measured at batch 1 in bf16 on the CPU and scaled by the micro-batch)\n")
    head = " | ".join(f"micro-batch {b}" for b in batches)
    print(f"| stage | activation checkpointing | params (M) | static GB | static GB, FSDP x{a.processes} | "
          f"activations GB/sample | {head} |")
    print("|---|---|---|---|---|---|" + "---|" * len(batches))
    for r in rows:
        cells = " | ".join(f"{v:.1f} ({_fits(v)})" for v in r["per_gpu_GB"].values())
        print(f"| {r['stage']} | {'on' if r['grad_checkpointing'] else 'off'} | {r['params_M']:.0f} | {r['static_GB']:.1f} | "
              f"{r['static_GB_fsdp']:.2f} | {r['activations_GB_per_sample']:.2f} | {cells} |")
    print(f"\n(fits: the smallest of {CARDS} GB cards whose {HEADROOM:.0%} holds the estimate)")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))


def _fits(gb: float) -> str:
    card = next((c for c in CARDS if gb <= HEADROOM * c), None)
    return f"{card} GB" if card else "> 80 GB"


if __name__ == "__main__":
    main()
