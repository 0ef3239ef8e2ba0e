"""What every algorithm file shares: the batch it learns from, one optimiser step, its state as a checkpoint
holds it, and what the trainer asks of an algorithm (Algorithm)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import torch
from torch import nn


@dataclass
class Batch:
    """One step's rows of every seed (trainer/replay.py gathers it)."""

    observations: torch.Tensor  # [S, B, ds], normalised
    actions: torch.Tensor  # [S, B, da] float, or [S, B] long (discrete)
    rewards: torch.Tensor  # [S, B]: already r', geo_iql.penalised_reward (c · (r − P[I]) by default)
    next_observations: torch.Tensor  # [S, B, ds], normalised
    dones: torch.Tensor  # [S, B] float: true terminals (no bootstrap)
    indices: torch.Tensor  # [S, B] long: rows of the full table
    penalties: torch.Tensor  # [S, B]: P[I] in raw reward units (zeros without a table)


class Algorithm(Protocol):
    """What the registry's classes are to the trainer: built by build_algorithm, trained by the loop, saved and
    resumed by Checkpointed's methods, acted with by the evaluators and policies."""

    Config: ClassVar[type]  # its hyperparameters, a dataclass
    PER_SEED: ClassVar[tuple[str, ...]]  # attributes besides its networks indexed by seed (first axis), as one seed's view slices them

    def __init__(self, cfg: Any, obs_dim: int, action_dim: int, seeds: list[int], device: Any, total_steps: int) -> None: ...

    def update(self, batch: Batch) -> dict[str, torch.Tensor]: ...

    def act(self, obs: torch.Tensor) -> torch.Tensor: ...

    def networks(self) -> dict[str, nn.Module]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


def optimise(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One step on `loss` [S] summed over members: each member keeps its own gradient.

    zero_grad first also drops what an earlier loss left in these parameters' gradients."""
    optimizer.zero_grad(set_to_none=True)
    loss.sum().backward()
    optimizer.step()


class Checkpointed:
    """`state_dict` / `load_state_dict` over the attributes named in STATE, each saved under its own name:
    networks, optimisers and LR schedules by their own state_dict, tensors by value (copied back in place),
    lists of generators by their states, anything else (a step count) as it is."""

    STATE: tuple[str, ...] = ()
    # Tensors (or lists) besides the networks whose first axis is the seed's member: what a one-seed view of the
    # algorithm (trainer/policy.py's seed_actor) cuts to that seed's row. Said, never guessed from a shape.
    PER_SEED: tuple[str, ...] = ()

    def networks(self) -> dict[str, nn.Module]:
        """The networks among STATE, by name (targets included): what a precision applies to."""
        return {name: value for name in self.STATE if isinstance(value := getattr(self, name), nn.Module)}

    def state_dict(self) -> dict:
        return {name: _saved(getattr(self, name)) for name in self.STATE}

    def load_state_dict(self, state: dict) -> None:
        for name in self.STATE:
            current = getattr(self, name)
            if hasattr(current, "load_state_dict"):
                current.load_state_dict(state[name])
            elif isinstance(current, torch.Tensor):
                with torch.no_grad():
                    current.copy_(state[name])
            elif _generators(current):
                for g, s in zip(current, state[name]):
                    g.set_state(s.cpu())
            else:
                setattr(self, name, state[name])


def state_mismatch(expected: Any, found: Any, where: str = "") -> str:
    """Where a checkpoint's state `found` does not fit `expected`, the state of the algorithm its config.json builds
    ("" where it fits): tensors by shape and dtype, dicts by their keys, lists by their length. An empty dict fits
    any (an optimiser's state before its first step); other values are the run's own (a step count, a rate)."""
    if isinstance(expected, torch.Tensor):
        if not isinstance(found, torch.Tensor):
            return f"{where} is {type(found).__name__} in the checkpoint, a tensor by config.json"
        if found.shape != expected.shape or found.dtype != expected.dtype:
            return f"{where} is {_shape(found)} in the checkpoint, {_shape(expected)} by config.json"
    elif isinstance(expected, dict) and expected:
        if not isinstance(found, dict) or set(found) != set(expected):
            keys = sorted(map(str, found)) if isinstance(found, dict) else type(found).__name__
            return f"{where or 'the state'} holds {keys} in the checkpoint, {sorted(map(str, expected))} by config.json"
        return next((m for key in expected if (m := state_mismatch(expected[key], found[key], f"{where}.{key}".lstrip(".")))), "")
    elif isinstance(expected, (list, tuple)):
        if not isinstance(found, (list, tuple)) or len(found) != len(expected):
            size = len(found) if isinstance(found, (list, tuple)) else type(found).__name__
            return f"{where} has {size} entries in the checkpoint, {len(expected)} by config.json"
        return next((m for i, (e, f) in enumerate(zip(expected, found)) if (m := state_mismatch(e, f, f"{where}[{i}]"))), "")
    return ""


def _shape(tensor: torch.Tensor) -> str:
    return f"{list(tensor.shape)} {str(tensor.dtype).removeprefix('torch.')}"


def _generators(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(g, torch.Generator) for g in value)


def _saved(value):
    if hasattr(value, "state_dict"):
        return value.state_dict()
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if _generators(value):
        return [g.get_state() for g in value]
    return value
