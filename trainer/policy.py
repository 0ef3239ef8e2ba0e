"""A trained run's policy outside the trainer: `load_policy(run_dir, seed)` and its export.

    act = load_policy("artifacts/runs/.../<timestamp>", seed=0)
    act(obs)            # raw observation [ds] → action [da] (continuous) or an index (discrete)
    act(batch)          # [M, ds] → [M, da] or [M]
    act.predict(obs)    # SB3's (action, None): stable_baselines3's evaluate_policy(act, env) runs it
    act.export("policy.pt")   # TorchScript: torch.jit.load("policy.pt")(obs [M, ds]) without this package
    act.export("policy.onnx", format="onnx")   # ONNX (the `onnx` extra): onnxruntime runs it

The algorithm is rebuilt from config.json (algo, hyperparameters, seeds, dims) and checkpoints/latest.pt;
observations are normalised with the run's own μ, σ + 1e-3 (config.json "state_normalisation"), in the
evaluator's arithmetic: (s − μ)/σ in the input's dtype (float64 env observations stay float64), then
float32. The whole ensemble runs and member `seeds.index(seed)` is kept, so the action is the one the
run's evaluation took for that observation, to the bit (a policy costs S× one member's forward; small).
An export holds that seed's actor only (`seed_actor`: the networks `act` calls, cut to the seed's members)
and the normalisation: no critic, no value network, no other seed.
"""
from __future__ import annotations

import copy
import functools
import io
import json
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import nn

from geo_common.atomic import atomic_path, refuse_foreign, refuse_input
from geo_common.errors import UserError
from geo_common.fields import is_int
from geo_common.run_dirs import refuse_inside_run
from geo_data.transitions import DISCRETE
from trainer.device import resolve_device
from trainer.nets import EnsembleLinear, set_precision
from trainer.options import FORMATS
from trainer.run import RunDir
from trainer.runlock import run_files
from trainer.trained import load_trained

ONNX_OPSET = 17  # what onnxruntime ≥ 1.14 runs; the actor needs MatMul, Add, Relu, Tanh, Clip, ArgMax only
# What every export records of itself (TorchScript: an extra file of the archive; ONNX: a metadata_props entry): the
# run, seed and step it is of, and the mark by which geo-export knows a file it may replace.
MARK = "geo-export.json"
SUFFIXES = (".onnx", ".pt", ".pth")  # names that say a format: the export's must be the one named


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
        if obs.dtype.kind not in "biuf":  # numpy would read strings as numbers and None as NaN
            raise UserError(f"observations must be numbers (bool, int or float), got dtype {obs.dtype}")
        if not np.issubdtype(obs.dtype, np.floating):
            obs = obs.astype(np.float64)
        with np.errstate(over="ignore", invalid="ignore"):  # a finite float64 beyond float32's range becomes inf here
            x = ((obs - self.obs_mean) / self.obs_std).astype(np.float32)
        # A discrete policy's NaN logits argmax to action 0, a continuous one's give NaN: a plausible action, silently.
        for values, what in ((obs, "hold NaN or inf"), (x, "hold values beyond float32's range once normalised")):
            if not np.isfinite(values).all():
                rows = np.flatnonzero(~np.isfinite(values.reshape(-1, self.obs_dim)).all(axis=1))
                raise UserError(f"observations {what} (row{'s' if len(rows) > 1 else ''} "
                                f"{', '.join(map(str, rows[:5]))}{', …' if len(rows) > 5 else ''})")
        return x

    @torch.no_grad()
    def __call__(self, obs: ArrayLike) -> np.ndarray:
        x = self.normalise(np.asarray(obs))
        single = x.ndim == 1
        x = torch.as_tensor(x.reshape(-1, self.obs_dim), device=self.device)
        # Every member sees the batch, [S, M, ds] contiguous like the evaluator's: the same kernels, the same bits.
        actions = self.algo.act(x.unsqueeze(0).expand(len(self.seeds), -1, -1).contiguous())[self.member]
        actions = actions.cpu().numpy()
        return actions[0] if single else actions

    def predict(self, observation: ArrayLike, state: Any = None, episode_start: ArrayLike | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """Stable-Baselines3's policy interface: (actions, None) for an observation [ds] or a vectorised batch
        [n_envs, ds]. The policy has no recurrent state (`state`, `episode_start` are ignored) and acts
        deterministically only, as the run's evaluation did."""
        if not deterministic:
            raise UserError("this policy is the run's deterministic one (its evaluation's action); "
                            "predict(..., deterministic=False) has no stochastic policy to sample")
        return self(observation), None

    @functools.cached_property
    def action_dim(self) -> int:
        """Action dimensions (continuous) or the number of actions (discrete): config.json's."""
        return int(RunDir(self.run_dir).read_config()["dataset"]["action_dim"])

    @property
    def observation_space(self) -> Any:
        """gymnasium's Box of raw observations [ds] (unbounded: the normalisation is inside)."""
        from gymnasium import spaces

        return spaces.Box(-np.inf, np.inf, shape=(self.obs_dim,), dtype=np.float32)

    @property
    def action_space(self) -> Any:
        """gymnasium's Box(−1, 1, [da]) of tanh actions, or Discrete(n) for a discrete dataset."""
        from gymnasium import spaces

        if self.action_kind == DISCRETE:
            return spaces.Discrete(self.action_dim)
        return spaces.Box(-1.0, 1.0, shape=(self.action_dim,), dtype=np.float32)

    def module(self) -> nn.Module:
        """A torch module of this seed's actor and the normalisation: raw observations [M, ds] (float32 or
        float64) → actions."""
        return _Exported(self)

    def export(self, path: str | Path, format: str = "torchscript") -> Path:
        """Write the policy (this seed's actor and the normalisation) as a file that runs without this package:
        TorchScript (torch.jit.load) or ONNX (onnxruntime; the `onnx` extra)."""
        if format not in FORMATS:
            raise UserError(f"--format {format!r}: expected one of {', '.join(FORMATS)}")
        path = Path(path).expanduser()
        if (path.suffix.lower() == ".onnx") != (format == "onnx") and path.suffix.lower() in SUFFIXES:
            raise UserError(f"--out {path}: a {path.suffix} name for a {format} file (onnxruntime and torch.jit.load "
                            f"tell them by their bytes, people by the name); give --format "
                            f"{'onnx' if path.suffix.lower() == '.onnx' else 'torchscript'} or another name")
        refuse_inside_run(path, "--out")  # any run's folder: a .pt in its checkpoints/ would be read as a checkpoint
        if format == "onnx":
            _require_onnx()
        if self.precision != "fp32":  # both bf16 paths are Python-side autograd Functions: not scriptable
            warnings.warn(f"{self.run_dir} trained with --precision {self.precision}; the export computes in fp32, "
                          "so its actions may differ from the run's evaluation in the last bits", stacklevel=2)
        refuse_foreign(path, _exported, "a policy geo-export wrote", "--out")  # before the work; never someone else's file
        example = torch.as_tensor(np.tile(self.obs_mean, (2, 1)), device=self.device)  # M is not baked in: [M, ds] any M
        mark = json.dumps({"run": str(self.run_dir), "seed": self.seed, "step": self.step, "precision": self.precision})
        buffer = io.BytesIO()  # into memory, so the file is written (atomically) by Python: errors in words
        with torch.no_grad(), _precision(self, "fp32"), warnings.catch_warnings():
            module = self.module()
            if format == "onnx":
                _write_onnx(module, example, buffer, mark)
            else:
                # TorchScript on purpose (geo-export's format): torch.jit.load runs it with no code of ours. The actor
                # is traced (its algorithm's act is not scriptable); the shape checks around it are scripted.
                warnings.filterwarnings("ignore", message=r".*torch\.jit\.(trace|script|save).* is deprecated",
                                        category=DeprecationWarning)
                module.actor = torch.jit.trace(module.actor, module.normalised(example).unsqueeze(0), check_trace=False)
                torch.jit.save(torch.jit.script(module), buffer, _extra_files={MARK: mark})
        with atomic_path(path) as tmp:
            tmp.write_bytes(buffer.getvalue())
        return path


def member_slice(module: nn.Module, members: int, member: int) -> nn.Module:
    """A copy of an ensemble network holding member `member` of `members` seeds only. A network of k·S
    ensemble members (twin critics: k = 2) gives seed m its members k·m … k·m + k − 1, as trainer/nets.py
    draws them."""
    module = copy.deepcopy(module)
    for layer in module.modules():
        if isinstance(layer, EnsembleLinear):
            k = layer.weight.shape[0] // members
            keep = slice(k * member, k * (member + 1))
            layer.weight = nn.Parameter(layer.weight[keep].clone(), requires_grad=False)
            layer.bias = nn.Parameter(layer.bias[keep].clone(), requires_grad=False)
    return module


def seed_actor(algo: Any, members: int, member: int, obs_dim: int) -> tuple[Any, dict[str, nn.Module]]:
    """(a one-seed view of `algo`, the networks its `act` calls, found by running `act` once): those networks cut
    to the seed's members, and what the algorithm declares per seed besides them (its PER_SEED: a CQL actor's
    log-std scale) to the seed's row. The view is a shallow copy: the run's algorithm is not changed."""
    networks = algo.networks()  # every network a checkpoint holds; act calls some of them
    called: set[str] = set()
    hooks = [m.register_forward_pre_hook(lambda *_, name=name: called.add(name)) for name, m in networks.items()]
    try:
        with torch.no_grad():
            algo.act(torch.zeros(members, 1, obs_dim, device=_device(networks)))
    finally:
        for hook in hooks:
            hook.remove()
    one = copy.copy(algo)
    actor = {name: member_slice(networks[name], members, member) for name in sorted(called)}
    for name, network in actor.items():
        setattr(one, name, network)
    for name in algo.PER_SEED:
        value = getattr(algo, name)
        setattr(one, name, value.detach()[member : member + 1].clone() if isinstance(value, torch.Tensor) else value[member : member + 1])
    return one, actor


def _device(networks: dict[str, nn.Module]) -> torch.device:
    return next(p.device for m in networks.values() for p in m.parameters())


class _Actor(nn.Module):
    """Seed `member`'s deterministic action of normalised observations [1, M, ds]; its parameters are that seed's
    actor only (registered by the names the algorithm gives them)."""

    def __init__(self, policy: Policy):
        super().__init__()
        one, actor = seed_actor(policy.algo, len(policy.seeds), policy.member, policy.obs_dim)
        for name, network in actor.items():
            setattr(self, name, network)
        self._act = one.act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._act(x)


class _Exported(nn.Module):
    """Raw observations [M, ds] or one [ds] (float32 or float64) → seed `member`'s deterministic actions. Its
    checks are Python here; geo-export scripts them around the traced actor, so that a file used without this package
    says what shape it takes rather than failing deep in a matmul."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.actor = _Actor(policy)
        self.register_buffer("obs_mean", torch.as_tensor(policy.obs_mean, device=policy.device))
        self.register_buffer("obs_std", torch.as_tensor(policy.obs_std, device=policy.device))
        self.obs_dim = int(policy.obs_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        single = obs.dim() == 1
        batch = obs.unsqueeze(0) if single else obs
        if not torch.jit.is_tracing() and (batch.dim() != 2 or batch.size(1) != self.obs_dim):  # ONNX's graph has its own
            raise ValueError("observations must be [M, " + str(self.obs_dim) + "] or [" + str(self.obs_dim)
                             + "], got " + str(list(obs.shape)))
        actions = self.actor(self.normalised(batch).unsqueeze(0))[0]
        return actions[0] if single else actions

    def normalised(self, batch: torch.Tensor) -> torch.Tensor:
        """Raw observations [M, ds] as the actor takes them: float64 input gets float64 arithmetic, as numpy's."""
        return ((batch - self.obs_mean) / self.obs_std).to(torch.float32)


def _require_onnx() -> None:
    try:
        import onnx  # noqa: F401  torch.onnx writes the model with it
    except ImportError:
        raise UserError("--format onnx needs the onnx package: pip install onnx onnxruntime, or the extra from a checkout "
                        "or wheel: pip install '.[onnx]' (geo-pessimism is not on PyPI)") from None


def _exported(path: Path) -> bool:
    """Whether `path` is a policy geo-export wrote, by its MARK: a TorchScript archive holding it as an extra file, or
    an ONNX model holding it in its metadata (a model or archive of someone else's does not)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any(name.endswith(f"/extra/{MARK}") for name in archive.namelist())
    except (zipfile.BadZipFile, OSError):
        pass
    try:
        import onnx

        return any(prop.key == MARK for prop in onnx.load(str(path), load_external_data=False).metadata_props)
    except Exception:  # not an ONNX model (protobuf's DecodeError and others), or no onnx to read one: not ours
        return False


def _write_onnx(module: nn.Module, example: torch.Tensor, buffer: io.BytesIO, mark: str) -> None:
    """The traced module as ONNX: input `observations` [M, ds] float32, output `actions`, M dynamic; `mark` in its
    metadata (MARK)."""
    import onnx

    # The TorchScript-based exporter: the traced graph above, no onnxscript needed (torch ≥ 2.9 calls it legacy).
    warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.onnx.*")
    warnings.filterwarnings("ignore", message=r".*legacy TorchScript-based ONNX export", category=DeprecationWarning)
    torch.onnx.export(module, (example.to(torch.float32),), buffer, dynamo=False, opset_version=ONNX_OPSET,
                      input_names=["observations"], output_names=["actions"],
                      dynamic_axes={"observations": {0: "batch"}, "actions": {0: "batch"}})
    model = onnx.load_from_string(buffer.getvalue())
    onnx.helper.set_model_props(model, {MARK: mark})
    buffer.seek(0)
    buffer.truncate()
    buffer.write(model.SerializeToString())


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
            raise UserError(f"{run.path} trained seeds {','.join(map(str, seeds))}: pick one (--seed N; from Python, seed=N)")
        seed = seeds[0]
    if not is_int(seed):  # int(0.5), int(True): another seed, silently
        raise UserError(f"seed={seed!r}: expected a whole number, one of the run's seeds ({','.join(map(str, seeds))})")
    if int(seed) not in seeds:
        raise UserError(f"{run.path} has no seed {seed} (its seeds: {','.join(map(str, seeds))})")
    torch_device = resolve_device(device)  # a device this machine lacks: one error before the checkpoint loads
    trained = load_trained(run, torch_device)
    if unfinished := _unfinished(run, trained.step):
        warnings.warn(UnfinishedRunWarning(unfinished), stacklevel=2)
    return Policy(trained.algo, trained.seeds, int(seed), trained.obs_mean, trained.obs_std, trained.action_kind,
                  trained.precision, trained.step, run.path, torch_device)


class UnfinishedRunWarning(UserWarning):
    """load_policy of a run that did not finish: one that failed (a non-finite loss) or is unfinished."""


def _unfinished(run: RunDir, step: int) -> str:
    """What a policy of checkpoint `step` must be told of its run ("" for a finished one): that it failed, on what
    (summary.json's "stopped"), or is unfinished, and which step the policy is from."""
    steps = int(run.read_config()["train"]["steps"])
    if step >= steps:
        return ""
    stopped = run.read_summary().get("stopped")
    if stopped:
        return (f"{run.path} failed: {stopped}, and stopped unfinished ({steps:,} steps planned); "
                f"the policy is its last finite checkpoint's, step {step:,}")
    return f"{run.path} is unfinished (interrupted, or still training): step {step:,} of {steps:,}; the policy is that checkpoint's"


def export_policy(run_dir: str | Path, seed: int | None, out: str | Path, format: str = "torchscript") -> Path:
    """load_policy(run_dir, seed).export(out, format): what `geo-export` does."""
    if format not in FORMATS:
        raise UserError(f"--format {format!r}: expected one of {', '.join(FORMATS)}")
    refuse_input(out, run_files(run_dir), "--out")  # e.g. --out RUN/checkpoints/latest.pt
    return load_policy(run_dir, seed).export(out, format)
