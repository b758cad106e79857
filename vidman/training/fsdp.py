"""FSDP2 for the trainer: sharded weights, gradients, AdamW state and EMA, with checkpoints in the
1-process format (``TrainConfig.fsdp``; docs/DESIGN.md, "Multi-process training")."""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:
    from vidman.training.ema import EMA


def fsdp_units(model: nn.Module) -> list[nn.Module]:
    """The modules FSDP shards as units of their own (wrap policy): every STDiT (or VidMan-GPT) block and every
    stage-2 adapter, each all-gathered just before it runs and freed after; the rest of the model
    (embedders, final layer, action head) is the root unit."""
    from vidman.models.adapter import GatedSelfAttentionAdapter
    from vidman.models.gpt import GPTBlock
    from vidman.models.stdit import STDiTBlock

    return [m for m in model.modules() if isinstance(m, (STDiTBlock, GPTBlock, GatedSelfAttentionAdapter))]


def shard_model(model: nn.Module, named: list[tuple[str, nn.Parameter]], device: torch.device):
    """A copy of ``model`` sharded over the processes with FSDP2 (``fully_shard`` per ``fsdp_units``
    and the root), and ``named``'s parameters in it. The caller's model stays whole (``unshard_into``
    gives it the trained weights): sharding replaces a module's parameters, so an optimizer, EMA or
    export holding the originals would see stale ones."""
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    sharded = copy.deepcopy(model)
    mesh = init_device_mesh(device.type, (torch.distributed.get_world_size(),))  # gloo on CPUs, NCCL on GPUs
    for unit in fsdp_units(sharded):
        fully_shard(unit, mesh=mesh)
    fully_shard(sharded, mesh=mesh)
    live = dict(sharded.named_parameters())
    missing = [n for n, _ in named if n not in live]
    if missing:
        raise ValueError(f"train(fsdp): params {missing[:5]} are not names of the model's parameters "
                         "(pass (name, parameter) pairs from model.named_parameters())")
    return sharded, [(n, live[n]) for n, _ in named]


def full_state(model: nn.Module, ema: EMA | None, optimizer, fsdp: bool, main: bool) -> dict | None:
    """{"model", "ema", "optimizer"} state dicts as one process holds them (whole tensors; the
    optimizer's state keyed by parameter index, ``Optimizer.state_dict``'s format), on the main
    process; None on the others. Under FSDP the shards are gathered, so every process must call it."""
    if not fsdp:
        return {"model": model.state_dict(), "ema": None if ema is None else ema.shadow,
                "optimizer": optimizer.state_dict()} if main else None
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_optimizer_state_dict

    whole = StateDictOptions(full_state_dict=True, cpu_offload=True)  # gathered onto rank 0's CPU; {} elsewhere
    out = {"model": get_model_state_dict(model, options=whole),
           "optimizer": _optimizer_by_index(get_optimizer_state_dict(model, optimizer, options=whole)),
           "ema": None if ema is None else ema.full_state(keep=main)}
    return out if main else None


def _optimizer_by_index(named_state: dict) -> dict:
    """torch.distributed.checkpoint's optimizer state (keyed by parameter name) keyed as
    ``Optimizer.state_dict()`` keys it: parameters numbered through the param groups in order."""
    if not named_state:  # not the main process
        return {}
    index: dict[str, int] = {}
    groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": [index.setdefault(n, len(index)) for n in g["params"]]}
              for g in named_state["param_groups"]]
    state = {index[n]: v for n, v in named_state["state"].items()}
    return {"state": dict(sorted(state.items())), "param_groups": groups}


def load_optimizer_state(model: nn.Module, optimizer, state: dict, fsdp: bool) -> None:
    """``optimizer.load_state_dict(state)``; under FSDP the whole tensors (every process holds them)
    are cut into each process's shards."""
    if not fsdp:
        optimizer.load_state_dict(state)
        return
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

    name_of = {id(p): n for n, p in model.named_parameters()}
    names = [name_of[id(p)] for g in optimizer.param_groups for p in g["params"]]
    if len(names) != sum(len(g["params"]) for g in state["param_groups"]):
        raise ValueError(f"the checkpoint's optimizer has {sum(len(g['params']) for g in state['param_groups'])} "
                         f"parameters, this model trains {len(names)}")
    named_state = {"state": {names[i]: v for i, v in state["state"].items()},
                   "param_groups": [{**g, "params": [names[i] for i in g["params"]]} for g in state["param_groups"]]}
    # strict=False: a parameter that never had a gradient (STDiT's cross-attention q_linear with a
    # one-token caption) has no AdamW state, as Optimizer.load_state_dict allows; the count is checked above
    set_optimizer_state_dict(model, optimizer, named_state, options=StateDictOptions(full_state_dict=True, strict=False))
    # set_optimizer_state_dict first makes every parameter's state (a step at lr 0): drop the ones the
    # checkpoint has none for, so that AdamW starts their step count where an unsharded resume would
    params = {name_of[id(p)]: p for g in optimizer.param_groups for p in g["params"]}
    for name in set(names) - set(named_state["state"]):
        optimizer.state.pop(params[name], None)


def unshard_into(plain: nn.Module, sharded: nn.Module) -> None:
    """The sharded model's trained weights gathered into the caller's whole ``plain`` model, on every process."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    plain.load_state_dict(get_model_state_dict(sharded, options=StateDictOptions(full_state_dict=True)))
