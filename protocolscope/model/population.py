"""Population training: S independent runs of one config (seeds differ) in one process.

The runs are stacked on the C-Net's group axis (``CNetSpec.population``): a
shared-parameter population has S weight groups, a -NS one S*n, so one batched matmul
per layer and step serves every member.  Each member keeps everything a run owns:

- its initial weights (member k is drawn exactly as ``train(..., seed=k)`` draws them);
- its episodes, exploration and channel noise (one generator per member,
  :mod:`protocolscope.streams`), so member k plays the same episodes as the single run;
- its optimiser state: RMSProp and Graves are element-wise, so one optimiser over the
  stacked tensors is S optimisers;
- its gradient clipping: the global norm is taken per member (:func:`clip_per_member`),
  never across members;
- its target network and its batch norm statistics (per group);
- its evaluation (its own test episodes) and its run directory (train.py).

Nothing mixes across members: every layer is per group, batch norm is per feature
column, and the loss is a sum of per-member losses over disjoint parameters.  A
member whose loss becomes NaN is dropped from the loss (its gradient is zero) and
reported; the others go on.

This module holds the stacking; :class:`protocolscope.training.learner.Learner` trains any
number of runs with it, a single run being a population of one.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from protocolscope.errors import require
from protocolscope.model.cnet import CNet


def _group_axis(full_shape: torch.Size, single_shape: torch.Size) -> int | None:
    """The one dimension where a stacked tensor's shape differs from a member's (the
    group axis); None for a tensor that is not per group (a counter)."""
    return next((d for d, (a, b) in enumerate(zip(full_shape, single_shape, strict=True))
                 if a != b), None)


def _member_slice(full: Tensor, single_shape: torch.Size, k: int) -> Tensor:
    """Member k's part of a stacked tensor (the whole tensor where it is not per group)."""
    d = _group_axis(full.shape, single_shape)
    return full if d is None else full.narrow(d, k * single_shape[d], single_shape[d])


def stack_networks(nets: Sequence[CNet]) -> CNet:
    """One population C-Net holding ``nets`` (same spec, population 1) as its members
    (one net is its own population of one)."""
    spec = nets[0].spec
    require(all(n.spec == spec for n in nets), "population members need one spec")
    require(spec.population == 1, "stack single runs, not populations")
    if len(nets) == 1:
        return nets[0]
    with torch.device("meta"):  # shapes only: the members' tensors fill it
        pop = CNet(dataclasses.replace(spec, population=len(nets)))
    single = nets[0].state_dict()
    states = [n.state_dict() for n in nets]
    full_shapes = pop.state_dict()
    stacked = {}
    for name, template in single.items():
        d = _group_axis(full_shapes[name].shape, template.shape)
        stacked[name] = (template.clone() if d is None  # not per group: member 0's
                         else torch.cat([s[name] for s in states], dim=d))
    pop.load_state_dict(stacked, assign=True)
    return pop.train(nets[0].training)


def member_network(pop: CNet, k: int) -> CNet:
    """A copy of member ``k`` of a population C-Net as a single-run C-Net."""
    spec = dataclasses.replace(pop.spec, population=1)
    with torch.device("meta"):
        single = CNet(spec)
    full = pop.state_dict()
    state = {name: _member_slice(full[name], t.shape, k).clone()
             for name, t in single.state_dict().items()}
    single.load_state_dict(state, assign=True)
    return single.train(pop.training)


def load_member_states(pop: CNet, states: Sequence[dict[str, Any]], key: str) -> None:
    """Load each member's single-run ``state_dict`` ``states[k][key]`` (a checkpoint's
    ``"model"`` or ``"target"``) into the population network ``pop``."""
    template = member_network(pop, 0)
    members = []
    for data in states:
        single = copy.deepcopy(template)
        single.load_state_dict(data[key])
        members.append(single)
    pop.load_state_dict(stack_networks(members).state_dict())


def member_optimizer_state(optimizer: torch.optim.Optimizer, pop: CNet, k: int,
                           template: CNet) -> dict[str, Any]:
    """Member ``k``'s slice of a population optimiser's ``state_dict()``, in the layout
    of the same optimiser over the single-run network ``template``."""
    state = optimizer.state_dict()
    shapes = [p.shape for p in template.parameters()]
    sliced = {}
    for idx, entry in state["state"].items():
        sliced[idx] = {key: (_member_slice(v, shapes[idx], k).clone()
                             if isinstance(v, Tensor) and v.dim() > 0 else v)
                       for key, v in entry.items()}
    return {"state": sliced, "param_groups": copy.deepcopy(state["param_groups"])}


def stack_optimizer_states(states: Sequence[dict[str, Any]], pop: CNet) -> dict[str, Any]:
    """The population optimiser state of the members' single-run ``states``."""
    params = list(pop.parameters())
    first = states[0]
    stacked = {}
    for idx, entry in first["state"].items():
        full = params[idx].shape
        stacked[idx] = {}
        for key, v in entry.items():
            d = _group_axis(full, v.shape) if isinstance(v, Tensor) and v.dim() > 0 else None
            if d is not None:
                stacked[idx][key] = torch.cat([s["state"][idx][key] for s in states], dim=d)
            else:
                stacked[idx][key] = v
    return {"state": stacked, "param_groups": copy.deepcopy(first["param_groups"])}


class _StateDict:
    """What :func:`protocolscope.runs.checkpoint.save_checkpoint` asks of an optimiser."""

    def __init__(self, state: dict[str, Any]) -> None:
        self._state = state

    def state_dict(self) -> dict[str, Any]:
        return self._state


def clip_per_member(params: Sequence[nn.Parameter], members: int, max_norm: float) -> Tensor:
    """Clip each member's global gradient L2 norm to ``max_norm``, as
    ``clip_grad_norm_`` does for a single run; returns the (S,) norms before clipping.

    Every parameter is group-major on its first axis, so ``grad.view(S, -1)`` is
    member k's gradient in row k.  One member is ``clip_grad_norm_`` itself, so that a
    run of one rounds exactly as it always did (tests/golden_curves.py).
    """
    if members == 1:
        return torch.nn.utils.clip_grad_norm_(params, max_norm, foreach=True).reshape(1)
    grads = [p.grad for p in params if p.grad is not None]
    norms = torch.stack([g.reshape(members, -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.view(members, -1).mul_(coef.unsqueeze(1))
    return norms
