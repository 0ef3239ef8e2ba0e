"""The training device: `--device` resolved and checked, which device a resume trains on, what config.json records
of it, and float32 matmuls pinned to IEEE fp32 on CUDA for the run (docs/training.md, "On a GPU").
"""
from __future__ import annotations

import contextlib
import importlib.metadata
import os

import torch

from geo_common import cpu
from geo_common.errors import UserError

TF32_OVERRIDE = "TORCH_ALLOW_TF32_CUBLAS_OVERRIDE"  # turns TF32 on inside cuBLAS whatever torch's flags say


def resolve_device(device: str) -> torch.device:
    """`--device` (auto | cpu | cuda[:i]) → the torch device, or one error naming what this machine has."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError:
        raise UserError(f"--device {device!r}: expected auto, cpu or cuda[:i]") from None
    if resolved.type not in ("cpu", "cuda"):
        raise UserError(f"--device {device!r}: expected auto, cpu or cuda[:i]")
    if resolved.type == "cpu" and resolved.index is not None:  # torch's cpu:1 is the CPU, recorded as another device
        raise UserError(f"--device {device!r}: cpu takes no index (it is every core; --threads sets how many)")
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"--device {device}: CUDA is not available on this machine")
        count = torch.cuda.device_count()
        if resolved.index is not None and resolved.index >= count:
            raise UserError(f"--device {device}: this machine has {count} CUDA device{'s' if count != 1 else ''} "
                            f"(cuda:0{f'..cuda:{count - 1}' if count > 1 else ''})")
    return resolved


def recorded_kind(config: dict) -> str:
    """The device kind a run trained on, from its config.json's "device" ("cpu", "cuda:0 (NVIDIA H100 ...)")."""
    return str(config.get("device") or "cpu").split(":")[0].split(" ")[0]


def resume_device(requested: str, stored: dict) -> str:
    """The device a resume trains on: `auto` is the run's own kind (not this machine's choice), anything else as
    asked (prepare then checks it is the same kind, and a changed device is recorded)."""
    return recorded_kind(stored) if requested == "auto" else requested


def check_resume_kind(run: str, stored: dict, device: torch.device) -> None:
    """A run continues on the kind of device it trained on: CPU and CUDA random streams differ, so a run continued
    on the other would not be the run (its checkpoint's generators would not even load)."""
    kind = recorded_kind(stored)
    if device.type != kind:
        raise UserError(f"{run} trained on {kind} (its config.json); resume it on {kind} (--device {kind}), "
                        f"or start a new run on {device.type}")


def _cublas_version() -> str | None:
    """cuBLAS's version as the installed wheel names it (torch links the nvidia-cublas wheel), None where none is."""
    for name in ("nvidia-cublas-cu12", "nvidia-cublas-cu13", "nvidia-cublas-cu11", "nvidia-cublas"):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return None


def label(device: torch.device) -> str:
    """config.json's "device": "cpu", or "cuda:0 (NVIDIA H100 80GB HBM3)" (`cuda` names its index: the current one)."""
    if device.type != "cuda":
        return str(device)
    index = torch.cuda.current_device() if device.index is None else device.index
    return f"cuda:{index} ({torch.cuda.get_device_name(device)})"


def describe(device: torch.device) -> dict:
    """config.json's "device_info": what the run computed on. CUDA: the GPU, the CUDA, cuBLAS and cuDNN versions,
    torch's float32 matmul precision (pinned: `pinned_fp32_matmuls`) and whether deterministic algorithms and
    cuBLAS's fixed workspace were set (what bit-exact resume on CUDA needs)."""
    if device.type != "cuda":
        return {"kind": device.type, "cpu": cpu.describe()}
    major, minor = torch.cuda.get_device_capability(device)
    return {
        "kind": "cuda", "gpu": torch.cuda.get_device_name(device), "capability": f"{major}.{minor}",
        "cpu": cpu.describe(),  # the host, where MuJoCo's evaluation runs
        "cuda": torch.version.cuda, "cublas": _cublas_version(), "cudnn": torch.backends.cudnn.version(),
        "matmul_precision": torch.backends.cuda.matmul.fp32_precision,
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
        "cublas_workspace_config": os.environ.get("CUBLAS_WORKSPACE_CONFIG"),
    }  # fmt: skip


@contextlib.contextmanager
def pinned_fp32_matmuls(device: torch.device):
    """float32 matmuls and convolutions in IEEE fp32 on CUDA for the block (TF32 off: torch's default, which any
    library may flip), restored afterwards. torch's per-backend API: the legacy one (allow_tf32,
    set_float32_matmul_precision) may not be mixed with it, and trainer/nets.py sets oneDNN's through it.
    TORCH_ALLOW_TF32_CUBLAS_OVERRIDE turns TF32 on below these flags, so a CUDA run refuses it."""
    if device.type == "cuda" and os.environ.get(TF32_OVERRIDE, "0") not in ("", "0"):
        raise UserError(f"{TF32_OVERRIDE} is set: cuBLAS would compute float32 matmuls in TF32 whatever the run asks; "
                        f"unset it to train on CUDA in fp32")
    flags = (torch.backends.cuda.matmul, torch.backends.cudnn)
    previous = [f.fp32_precision for f in flags]
    for f in flags:
        f.fp32_precision = "ieee"
    try:
        yield
    finally:
        for f, value in zip(flags, previous):
            f.fp32_precision = value
