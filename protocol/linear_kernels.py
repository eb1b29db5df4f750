"""The policy's linear layers, run on the CPU by oneDNN's matrix products where those are faster.

PyTorch runs a float32 ``nn.Linear`` on the CPU through MKL. On an AMD EPYC with AVX-512 MKL
still takes its AVX2 code, about 40 GMAC/s on one core, while oneDNN, the library PyTorch's
convolutions already run on, uses AVX-512 and reaches about 100: twice as fast for the
learner's 512-sample minibatches through the heads, the update 1.15x faster
(``results/benchmarks/linear_kernels.json``). On an AVX2-only EPYC it is the other way round:
oneDNN's products are 0.81-0.94x MKL's, the update 0.94x (``linear_kernels_avx2.json``). So
``learner.onednn_linear = "auto"`` (the default) takes oneDNN only where PyTorch's CPU
capability is AVX-512; "on" and "off" choose for every CPU. Small products (an actor's batch
of 8, the 4-unit action output) stay on MKL, where oneDNN's per-call overhead would cost more
than it saves.

It is the same float32 arithmetic summed in another order: outputs and gradients agree with
PyTorch's to float32 rounding (relative 1e-6; ``tests/test_linear_kernels.py``). Off the CPU,
under autocast, in other dtypes, or where this PyTorch has no oneDNN linear, the layer is
PyTorch's own.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

try:  # a private op of PyTorch's oneDNN build (what its CPU compiler fuses linear layers into)
    _onednn_linear: Any = torch.ops.mkldnn._linear_pointwise
except (AttributeError, RuntimeError):
    _onednn_linear = None

# Multiply-accumulates of one call above which oneDNN is faster on the CPU (timed per layer shape,
# benchmarks/parts/linear_kernels.py): a forward alone from about 2M; with its backward (three
# products, and the autograd function's own cost) from about 8M, for at least 32 rows.
FORWARD_MACS = 2 ** 21
TRAINING_MACS = 2 ** 23
TRAINING_ROWS = 32


def wanted(setting: str) -> bool:
    """Whether ``learner.onednn_linear``'s value ("auto", "on", "off") runs the large products by oneDNN here."""
    if setting not in ("auto", "on", "off"):
        raise ValueError(f"learner.onednn_linear is {setting!r}; choose 'auto' (oneDNN on AVX-512 CPUs), 'on' or 'off'")
    if setting == "auto":
        # Measured both ways: faster on AVX-512 (1.15x the update), slower on AVX2 alone (0.94x).
        return torch.backends.cpu.get_cpu_capability() == "AVX512"
    return setting == "on"


def onednn(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``x @ weight.T + bias`` by oneDNN (``x``: (rows, in), ``weight``: (out, in))."""
    return _onednn_linear(x, weight, bias, "none", [], "")


class _OneDnnLinear(torch.autograd.Function):
    """The forward and both gradients by oneDNN; transposed operands are passed as views."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return onednn(x, weight, bias)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        grad_x = onednn(grad, weight.t(), None) if ctx.needs_input_grad[0] else None
        grad_weight = onednn(grad.t(), x.t(), None) if ctx.needs_input_grad[1] else None
        grad_bias = grad.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


def usable(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether oneDNN runs this product, and can be expected to run it faster than PyTorch's default."""
    if _onednn_linear is None or x.dim() != 2:
        return False
    macs = x.shape[0] * weight.shape[0] * weight.shape[1]
    if macs < FORWARD_MACS:  # first, and cheap: most of an actor's products end here
        return False
    if (x.device.type != "cpu" or x.dtype != torch.float32 or weight.dtype != torch.float32
            or torch.is_autocast_enabled("cpu")):
        return False
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad):
        return macs >= TRAINING_MACS and x.shape[0] >= TRAINING_ROWS
    return True  # a forward product of at least FORWARD_MACS


class Linear(nn.Linear):
    """``nn.Linear`` (the same parameters and state dict) that runs its large CPU products by oneDNN."""

    def __init__(self, in_features: int, out_features: int, use_onednn: bool = True) -> None:
        super().__init__(in_features, out_features)
        self.use_onednn = use_onednn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.use_onednn and usable(x, self.weight)):
            return F.linear(x, self.weight, self.bias)
        if torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad):
            return _OneDnnLinear.apply(x, self.weight, self.bias)
        return onednn(x, self.weight, self.bias)
