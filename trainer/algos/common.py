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
