"""A trained run's policy outside the trainer: `load_policy(run_dir, seed)` and its TorchScript export.

    act = load_policy("artifacts/runs/.../<timestamp>", seed=0)
    act(obs)            # raw observation [ds] → action [da] (continuous) or an index (discrete)
    act(batch)          # [M, ds] → [M, da] or [M]
    act.export("policy.pt")   # TorchScript: torch.jit.load("policy.pt")(obs [M, ds]) without this package

The algorithm is rebuilt from config.json (algo, hyperparameters, seeds, dims) and checkpoints/latest.pt;
observations are normalised with the run's own μ, σ + 1e-3 (config.json "state_normalisation"), in the
evaluator's arithmetic: (s − μ)/σ in the input's dtype (float64 env observations stay float64), then
float32. The whole ensemble runs and member `seeds.index(seed)` is kept, so the action is the one the
run's evaluation took for that observation, to the bit (a policy costs S× one member's forward; small).
"""
from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from geo_common.atomic import atomic_path, refuse_input
from geo_common.errors import UserError
from trainer.nets import set_precision
from trainer.run import RunDir
from trainer.runlock import run_files
from trainer.trained import load_trained

FORMATS = ("torchscript",)


class Policy:
    """One seed's deterministic policy: `policy(obs)` maps raw observations to actions (numpy in, numpy out)."""

    def __init__(self, algo, seeds: list[int], seed: int, obs_mean: np.ndarray, obs_std: np.ndarray,
                 action_kind: str, precision: str, step: int, run_dir: Path, device: torch.device):
        self.algo, self.seeds, self.seed, self.member = algo, list(seeds), int(seed), list(seeds).index(seed)
        self.obs_mean = np.asarray(obs_mean, dtype=np.float32)
        self.obs_std = np.asarray(obs_std, dtype=np.float32)
        self.obs_dim = len(self.obs_mean)
        self.action_kind, self.precision, self.step, self.run_dir = action_kind, precision, step, run_dir
        self.device = device

    def normalise(self, obs: np.ndarray) -> np.ndarray:
        """(s − μ)/σ as float32, computed as the evaluator does (numpy, in the observation's own dtype)."""
        obs = np.asarray(obs)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.obs_dim:
            raise UserError(f"observations must be [{self.obs_dim}] or [M, {self.obs_dim}], got shape {obs.shape}")
        if not np.issubdtype(obs.dtype, np.floating):
            obs = obs.astype(np.float64)
        return ((obs - self.obs_mean) / self.obs_std).astype(np.float32)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = self.normalise(obs)
        single = x.ndim == 1
        x = torch.as_tensor(x.reshape(-1, self.obs_dim), device=self.device)
        # Every member sees the batch, [S, M, ds] contiguous like the evaluator's: the same kernels, the same bits.
        actions = self.algo.act(x.unsqueeze(0).expand(len(self.seeds), -1, -1).contiguous())[self.member]
        actions = actions.cpu().numpy()
        return actions[0] if single else actions

    def module(self) -> nn.Module:
        """A torch module: raw observations [M, ds] (float32 or float64) → actions, the normalisation inside."""
        return _Exported(self)

    def export(self, path: str | Path, format: str = "torchscript") -> Path:
        """Write the policy as a TorchScript file that torch.jit.load runs without this package."""
        if format not in FORMATS:
            raise UserError(f"--format {format!r}: expected one of {', '.join(FORMATS)}")
        if self.precision != "fp32":  # oneDNN's bf16 mode is a Python-side autograd Function: not scriptable
            warnings.warn(f"{self.run_dir} trained with --precision {self.precision}; the export computes in fp32, "
                          "so its actions may differ from the run's evaluation in the last bits", stacklevel=2)
        module = self.module()
        example = torch.as_tensor(np.tile(self.obs_mean, (2, 1)), device=self.device)  # M is not baked in: [M, ds] any M
        with torch.no_grad(), _precision(self, "fp32"), warnings.catch_warnings():
            # TorchScript on purpose (geo-export's format): torch.jit.load runs the traced graph with no code of ours.
            warnings.filterwarnings("ignore", message=r".*torch\.jit\.trace.* is deprecated", category=DeprecationWarning)
            traced = torch.jit.trace(module, example, check_trace=False)
            warnings.filterwarnings("ignore", message=r".*torch\.jit\.save.* is deprecated", category=DeprecationWarning)
            buffer = io.BytesIO()
            torch.jit.save(traced, buffer)  # into memory, so the file is written (atomically) by Python: errors in words
        path = Path(path).expanduser()
        with atomic_path(path) as tmp:
            tmp.write_bytes(buffer.getvalue())
        return path


class _Exported(nn.Module):
    def __init__(self, policy: Policy):
        super().__init__()
        algo = policy.algo
        # The algorithm's networks as submodules (their weights become the module's parameters).
        self.nets = nn.ModuleDict({k: m for k, m in vars(algo).items() if isinstance(m, nn.Module)})
        for value in [*self.nets.parameters(), *(v for v in vars(algo).values() if isinstance(v, nn.Parameter))]:
            value.requires_grad_(False)  # a traced graph may hold tensors as constants only if they need no grad
        self.register_buffer("obs_mean", torch.as_tensor(policy.obs_mean, device=policy.device))
        self.register_buffer("obs_std", torch.as_tensor(policy.obs_std, device=policy.device))
        self.members, self.member = len(policy.seeds), policy.member
        self._act = algo.act

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = ((obs - self.obs_mean) / self.obs_std).to(torch.float32)  # float64 input: float64 arithmetic, as numpy
        return self._act(x.unsqueeze(0).expand(self.members, -1, -1).contiguous())[self.member]


class _precision:
    def __init__(self, policy: Policy, precision: str):
        self.policy, self.precision = policy, precision

    def __enter__(self):
        set_precision(self.policy.algo.networks().values(), self.precision)

    def __exit__(self, *exc):
        set_precision(self.policy.algo.networks().values(), self.policy.precision)


def load_policy(run_dir: str | Path, seed: int | None = None, device: str = "cpu") -> Policy:
    """Seed `seed`'s deterministic policy from a run directory (config.json + checkpoints/latest.pt).

    `seed` may be left out when the run has one seed. The policy is the checkpoint's: the final one for a
    finished run, the last written for an interrupted one (`policy.step`)."""
    run = RunDir(run_dir)
    seeds = [int(s) for s in run.read_config()["train"]["seeds"]]
    if seed is None:
        if len(seeds) != 1:
            raise UserError(f"{run.path} trained seeds {','.join(map(str, seeds))}: pick one with seed=")
        seed = seeds[0]
    if int(seed) not in seeds:
        raise UserError(f"{run.path} has no seed {seed} (its seeds: {','.join(map(str, seeds))})")
    try:
        torch_device = torch.device(device)
    except RuntimeError:
        raise UserError(f"--device {device!r}: expected cpu or cuda[:i]") from None
    trained = load_trained(run, torch_device)
    return Policy(trained.algo, trained.seeds, int(seed), trained.obs_mean, trained.obs_std, trained.action_kind,
                  trained.precision, trained.step, run.path, torch_device)


def export_policy(run_dir: str | Path, seed: int | None, out: str | Path, format: str = "torchscript") -> Path:
    """load_policy(run_dir, seed).export(out, format): what `geo-export` does."""
    if format not in FORMATS:
        raise UserError(f"--format {format!r}: expected one of {', '.join(FORMATS)}")
    refuse_input(out, run_files(run_dir), "--out")  # e.g. --out RUN/checkpoints/latest.pt
    return load_policy(run_dir, seed).export(out, format)
