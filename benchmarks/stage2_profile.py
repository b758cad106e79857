"""Where the tiny preset's stage-2 training step spends its time: torch.profiler over this checkout's step.

The same network, synthetic data and training loop as ``stage2_step.py`` (data gather, fwd+bwd,
clipping, AdamW, EMA). Prints each op group's share of the profiled CPU time (copies, matmuls, GELU,
softmax, layer norm, other elementwise ops, the optimizer and EMA), the top ops, and the GELU forms at
the shape the network runs them: Open-Sora's tanh form (the presets') against the exact erf form,
forward + backward in bf16, the op alone. The shares are what a speed-up can remove; under load the
seconds grow, the shares much less.

    .venv/bin/python benchmarks/stage2_profile.py [--steps 15] [--batch-size 32] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

GROUPS = {  # aten op -> group; copy_ carries the work of _to_copy (dtype casts) and clone (layout copies)
    "copies (casts, layout)": ("aten::copy_",),
    "matmuls": ("aten::mm", "aten::bmm", "aten::addmm", "aten::mkldnn_convolution", "aten::convolution_backward"),
    "GELU (tanh form)": ("aten::gelu", "aten::gelu_backward"),
    "softmax": ("aten::_softmax", "aten::_softmax_backward_data"),
    "layer norm": ("aten::native_layer_norm", "aten::native_layer_norm_backward"),
    "other elementwise": ("aten::mul", "aten::add", "aten::add_", "aten::mul_", "aten::sum", "aten::cat", "aten::sub",
                          "aten::div", "aten::where", "aten::tanh", "aten::silu", "aten::neg", "aten::masked_fill"),
    "optimizer and EMA": ("aten::_fused_adamw_", "aten::lerp_", "aten::linalg_vector_norm", "aten::_foreach_mul_",
                          "aten::_foreach_add_", "aten::_foreach_lerp_", "aten::_foreach_norm"),
}


def shares(events) -> tuple[dict[str, float], float]:
    """({group: share of the total self CPU time}, total seconds) of profiler ``key_averages()`` rows;
    ops in no group count as "other"."""
    total = sum(e.self_cpu_time_total for e in events)
    of = {op: g for g, ops in GROUPS.items() for op in ops}
    out = dict.fromkeys([*GROUPS, "other"], 0.0)
    for e in events:
        out[of.get(e.key, "other")] += e.self_cpu_time_total / total
    return out, total / 1e6


def gelu_forms(shape: tuple[int, ...], repeats: int = 30) -> dict[str, float]:
    """Median ms of forward + backward of each GELU form on a bf16 tensor of ``shape``."""
    import torch
    import torch.nn.functional as F

    x0 = torch.randn(*shape, dtype=torch.bfloat16)
    forms = {"tanh (the presets')": lambda x: F.gelu(x, approximate="tanh"), "erf (exact)": F.gelu}
    out = {}
    for name, fn in forms.items():
        times = []
        for _ in range(repeats):
            x = x0.clone().requires_grad_()
            t = time.perf_counter()
            fn(x).sum().backward()
            times.append(time.perf_counter() - t)
        out[name] = statistics.median(times) * 1e3
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(a.threads)
    import torch
    from torch.profiler import ProfilerActivity, profile

    from stage2_step import setup  # benchmarks/, the script's own folder, is first on sys.path

    from vidman.training.trainer import train

    torch.set_num_threads(a.threads)
    net, source, cfg = setup(a.steps, a.batch_size)
    gelu_shapes = []
    hooks = [m.register_forward_hook(lambda mod, inp, out: gelu_shapes.append(tuple(inp[0].shape)))
             for m in net.modules() if isinstance(m, torch.nn.GELU)]
    with tempfile.TemporaryDirectory() as run, profile(activities=[ProfilerActivity.CPU]) as prof:
        train(net, source, cfg, run, params=net.trainable_parameters())
    for h in hooks:
        h.remove()
    events = prof.key_averages()
    share, seconds = shares(events)
    print(f"stage-2 step, tiny preset, batch {a.batch_size}, {a.threads} thread(s), {a.steps} steps profiled: "
          f"{seconds / a.steps:.3f} s/step of self CPU time (the profiler adds its own)")
    for g, v in sorted(share.items(), key=lambda kv: -kv[1]):
        print(f"  {g:<26} {100 * v:5.1f}%")
    print(events.table(sort_by="self_cpu_time_total", row_limit=12))
    shape = max(set(gelu_shapes), key=lambda s: gelu_shapes.count(s) * torch.Size(s).numel())
    forms = gelu_forms(shape)
    print(f"GELU, forward + backward, bf16 {shape} (the network's most costly GELU shape, "
          f"{len(gelu_shapes) // a.steps} GELU calls a step):")
    for name, ms in forms.items():
        print(f"  {name:<22} {ms:6.2f} ms")
    print(f"reproduce: .venv/bin/python benchmarks/stage2_profile.py --steps {a.steps} --batch-size {a.batch_size} "
          f"--threads {a.threads}")


if __name__ == "__main__":
    main()
