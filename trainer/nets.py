"""Ensembles of small MLPs: one member per seed, trained together with batched matmuls.

Member i's weights are drawn from a generator seeded with seeds[i], in the same order whatever
the ensemble size, so member 0 of a 5-seed run starts exactly where a 1-seed run would.
Losses are summed over members (each member's own mean), so each member's gradient is the
gradient it would get alone.

Precision (`set_precision`): "fp32" computes everything in float32. The two bf16 precisions compute the
matmuls between hidden layers (forward and backward; ~95% of the FLOPs of a 256-wide MLP) on bfloat16
inputs with float32 accumulation; the input and output layers, weights, Adam's state, TD targets,
advantages and losses stay float32 (a bf16 *stored* Q of ~300 would resolve only steps of ~2, too coarse
for a TD error).
- "bf16": oneDNN's implicit reduced precision on float32 tensors (AMX on recent Xeons, like TF32 on GPUs).
  Every tensor stays float32. CPUs whose bf16 units oneDNN's mode does not use compute fp32 in it.
- "bf16-tensors": the hidden matmuls take and give bfloat16 tensors (the weights cast per step from their
  float32 masters; each weight gradient cast back to float32, each bias gradient summed in float32). It
  runs on every bf16 unit torch has a kernel for: AVX512-BF16 without AMX (AMD EPYC Zen 4/5), and CUDA.
  The hidden activations between those matmuls are bfloat16.
"""
from __future__ import annotations

import functools
import math
from contextlib import contextmanager
from typing import Iterable, Sequence

import torch
from torch import nn

from geo_common import cpu
from trainer.options import PRECISIONS, REQUESTS



def member_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def device_generator(seed: int, device: torch.device | str) -> torch.Generator:
    """A generator seeded with `seed` that draws on `device`. The meta device (the tests' device check: shapes and
    devices, no numbers) has no generators: a CPU one stands in, whose draws on meta make no numbers either."""
    device = torch.device(device)
    return torch.Generator(device="cpu" if device.type == "meta" else device).manual_seed(int(seed))


def adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one pass over each tensor instead of ~10 elementwise ones)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


class EnsembleLinear(nn.Module):
    """y[m] = x[m] @ W[m] + b[m] for every member m; x is [M, B, in]."""

    def __init__(self, in_features: int, out_features: int, generators: Sequence[torch.Generator]):
        super().__init__()
        members = len(generators)
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        # nn.Linear's default init (kaiming_uniform with a=√5 ⇒ U(±1/√in)), per member generator.
        bound = 1.0 / math.sqrt(in_features)
        with torch.no_grad():
            for m, g in enumerate(generators):
                self.weight[m].copy_(torch.rand(in_features, out_features, generator=g) * 2 * bound - bound)
                self.bias[m].copy_(torch.rand(1, out_features, generator=g) * 2 * bound - bound)

    def forward(self, x: torch.Tensor, precision: str = "fp32") -> torch.Tensor:
        if precision == "bf16":
            return _ReducedPrecisionBaddbmm.apply(self.bias, x, self.weight)
        if precision == "bf16-tensors":
            return _Bf16Baddbmm.apply(self.bias, x, self.weight)
        if x.dtype != self.weight.dtype:  # a bf16-tensors hidden layer's output entering a float32 layer
            x = x.to(self.weight.dtype)
        # is_tracing first: a traced shape compared to NARROW_OUT is a tensor turned into a bool (a TracerWarning)
        if not torch.jit.is_tracing() and torch.is_grad_enabled() and x.device.type == "cpu" and self.weight.shape[2] <= NARROW_OUT:
            return _NarrowBaddbmm.apply(self.bias, x, self.weight)  # training: its backward is the gain
        # Inference (evaluation, exports: a traced graph cannot hold a Python autograd.Function) takes plain baddbmm.
        return torch.baddbmm(self.bias, x, self.weight)


# Output layers at most this wide (Q and V: 1, the actor: the action's size) take _NarrowBaddbmm on the CPU.
NARROW_OUT = 16


class _NarrowBaddbmm(torch.autograd.Function):
    """b + x @ W for a narrow W [M, in, out ≤ NARROW_OUT], each product arranged so that the GEMM's output is wide:
    on the CPU a GEMM with N = 1–16 runs several times slower than its transpose (a 256 → 1 layer's ∂W 5–8×). Worth
    it where the step is bound by arithmetic (CQL: 1.08×; IQL's memory-bound step: no change; docs/training.md)."""

    @staticmethod
    def forward(ctx, bias, x, weight):
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias.transpose(1, 2), weight.transpose(1, 2), x.transpose(1, 2)).transpose(1, 2).contiguous()

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        need_bias, need_x, need_weight = ctx.needs_input_grad
        grad_x = grad_weight = None
        if need_x:  # grad @ Wᵀ: an outer product where out is 1
            grad_x = grad * weight.transpose(1, 2) if weight.shape[2] == 1 else torch.bmm(grad, weight.transpose(1, 2))
        if need_weight:  # xᵀ @ grad = (gradᵀ @ x)ᵀ
            grad_weight = torch.bmm(grad.transpose(1, 2), x).transpose(1, 2).contiguous()
        return grad.sum(1, keepdim=True) if need_bias else None, grad_x, grad_weight


@contextmanager
def _matmul_precision(precision: str):
    """oneDNN's float32 matmul mode for the block ("bf16": bfloat16 inputs, float32 accumulate and output)."""
    flags = torch.backends.mkldnn.matmul
    previous, flags.fp32_precision = flags.fp32_precision, precision
    try:
        yield
    finally:
        flags.fp32_precision = previous


class _ReducedPrecisionBaddbmm(torch.autograd.Function):
    """b + x @ W with its three backward matmuls in oneDNN's bf16 mode; float32 tensors throughout."""

    @staticmethod
    def forward(ctx, bias, x, weight):
        ctx.save_for_backward(x, weight)
        with _matmul_precision("bf16"):
            return torch.baddbmm(bias, x, weight)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        need_bias, need_x, need_weight = ctx.needs_input_grad
        with _matmul_precision("bf16"):
            grad_x = torch.bmm(grad, weight.transpose(1, 2)) if need_x else None
            grad_weight = torch.bmm(x.transpose(1, 2), grad) if need_weight else None
        return grad.sum(1, keepdim=True) if need_bias else None, grad_x, grad_weight


class _Bf16Baddbmm(torch.autograd.Function):
    """b + x @ W on bfloat16 tensors (x and the float32 master W cast here); the gradients of W and b float32."""

    @staticmethod
    def forward(ctx, bias, x, weight):
        x, weight = x.to(torch.bfloat16), weight.to(torch.bfloat16)
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias.to(torch.bfloat16), x, weight)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        need_bias, need_x, need_weight = ctx.needs_input_grad
        grad = grad.to(torch.bfloat16)
        grad_x = torch.bmm(grad, weight.transpose(1, 2)) if need_x else None  # autograd casts it to x's dtype
        grad_weight = torch.bmm(x.transpose(1, 2), grad).float() if need_weight else None
        return grad.float().sum(1, keepdim=True) if need_bias else None, grad_x, grad_weight


class EnsembleMLP(nn.Module):
    """in → hidden... → out, ReLU between layers; optional output activation (e.g. tanh)."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        generators: Sequence[torch.Generator],
        hidden: Sequence[int] = (256, 256),
        output_activation: nn.Module | None = None,
    ):
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            layers.append(EnsembleLinear(a, b, generators))
            if i < len(dims) - 2:
                layers.append(nn.ReLU())
        if output_activation is not None:
            layers.append(output_activation)
        self.net = nn.Sequential(*layers)  # kept as one Sequential: checkpoints name its entries
        self.linears = [m for m in layers if isinstance(m, EnsembleLinear)]
        self.output_activation = output_activation
        self.precision = "fp32"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.linears) - 1
        for i, layer in enumerate(self.linears):
            x = layer(x, self.precision if 0 < i < last else "fp32")  # hidden → hidden only
            if i < len(self.linears) - 1:
                x = torch.relu_(x)  # in place: a matmul's backward does not need its output
        return x if self.output_activation is None else self.output_activation(x)


def _bf16_mode_rounds() -> bool:
    """Whether oneDNN's bf16 matmul mode really rounds its inputs to bfloat16 here, probed on the nets' own call
    (a batched 256-wide baddbmm): 1 + 2⁻¹⁰ is 1 in bfloat16, so 256 such products sum to 256, not 256.25.
    Where oneDNN has no kernel for the mode it computes fp32: on CPUs without bf16 units, and (torch 2.13) on an
    AVX512-BF16 AMD EPYC Zen 4 without AMX, whose bf16 units it uses for bf16 tensors only (its fp32 kernel in the
    mode differs from the plain one in the last bits)."""
    x = torch.full((2, 64, 256), 1 + 2**-10)
    weight, bias = torch.ones(2, 256, 256), torch.zeros(2, 1, 256)
    with _matmul_precision("bf16"):
        reduced = torch.baddbmm(bias, x, weight)
    return not torch.equal(reduced, torch.baddbmm(bias, x, weight))


def bf16_tensor_units() -> bool:
    """Whether this CPU has bf16 units (AMX-BF16, AVX512-BF16): torch's bf16 tensor kernels use both."""
    return bool({"amx_bf16", "avx512_bf16"} & cpu.flags())


@functools.cache
def bf16_support() -> str:
    """What oneDNN's bf16 mode computes on this CPU: "native" (on bf16 units, faster than fp32), "emulated" (it
    rounds without the units: bf16 numbers, slower than fp32) or "none" (it computes fp32)."""
    if not _bf16_mode_rounds():
        return "none"
    return "native" if bf16_tensor_units() else "emulated"


# The CPU kinds (geo_common.cpu.kind()) where `auto` picks bf16 tensors, each with its evidence: bf16 tensors trained
# as fp32 does by issue 46's rule (docs/notebook.md, 2026-12-24 17:50: IQL and Geo-IQL × 5 seeds × 50k on hopper and
# walker2d, every Δ IQM's CI containing 0) and ran faster than fp32 in bench/bench_train.py, both on that kind. None
# yet: the validation has not run (docs/training.md).
BF16_TENSORS_VALIDATED: dict[str, str] = {}


def bf16_tensors_validated() -> bool:
    """Whether bf16 tensors are validated against fp32, and faster, on this CPU's kind (BF16_TENSORS_VALIDATED)."""
    return cpu.kind() in BF16_TENSORS_VALIDATED


def effective_precision(requested: str, device_type: str) -> tuple[str, str | None]:
    """The precision a run computes in for `--precision requested` on this device, and a warning to give, if any.

    bf16: oneDNN's mode ("bf16") where it runs on bf16 units (AMX), else bf16 tensors ("bf16-tensors") where the CPU
    has bf16 units the mode does not use (AVX512-BF16 without AMX) and on CUDA, else the mode where it emulates bf16,
    else fp32 (the mode would compute fp32 anyway). bf16-tensors: bf16 tensors everywhere (torch emulates them, slowly,
    on a CPU without bf16 units). auto: the mode where it runs on bf16 units, else bf16 tensors on a CPU kind where
    they are validated against fp32 and faster (BF16_TENSORS_VALIDATED), else fp32 (docs/training.md).
    """
    if requested not in REQUESTS:
        raise ValueError(f"precision {requested!r}: expected one of {', '.join(REQUESTS)}")
    if requested == "fp32":
        return "fp32", None
    if requested == "bf16-tensors":
        slow = device_type == "cpu" and not bf16_tensor_units()
        return "bf16-tensors", ("this CPU has neither AMX-BF16 nor AVX512-BF16: --precision bf16-tensors is emulated, "
                                "slower than fp32") if slow else None
    if device_type != "cpu":
        return ("fp32" if requested == "auto" else "bf16-tensors"), None
    support = bf16_support()
    if requested == "auto":
        return ("bf16" if support == "native" else "bf16-tensors" if bf16_tensor_units() and bf16_tensors_validated()
                else "fp32"), None
    if support == "native":
        return "bf16", None
    if bf16_tensor_units():
        return "bf16-tensors", None
    if support == "none":
        return "fp32", ("this CPU has neither AMX-BF16 nor AVX512-BF16 and oneDNN's bf16 matmul mode computes fp32 on "
                        "it: --precision bf16 computes fp32 (recorded as the run's precision)")
    return "bf16", "this CPU has neither AMX-BF16 nor AVX512-BF16: --precision bf16 is emulated, slower than fp32"


def set_precision(modules: Iterable[nn.Module], precision: str) -> None:
    """Every EnsembleMLP inside `modules` computes its hidden layers in `precision` (PRECISIONS)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    for module in modules:
        for m in module.modules():
            if isinstance(m, EnsembleMLP):
                m.precision = precision


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Q̄ ← (1 − τ)Q̄ + τQ, every tensor in one foreach call."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
