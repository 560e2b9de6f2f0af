"""A Linear whose product, small and compiled, becomes loops the compiler fuses.

The GLC's and GVM's MLPs are tiny at batch 1 (64 wide: a few thousand multiply-adds a layer).
Inside ``torch.compile`` inductor sends every ``addmm`` to an external GEMM call with its own
output buffer, and at this size the call and the buffer cost more than the arithmetic. Written as a
broadcast product and a sum over the input dimension, the layer becomes loops that inductor fuses
with the bias and the ReLU, forward and backward. Eagerly the GEMM stays (there it is the fastest
form). The two forms are the same maths; their sums run in another order (float rounding).

The G2O's products (``fused_layer``: the node transform and the messages) stay GEMMs: written this
way they ran slower (the policy forward 0.18 -> 0.30 ms compiled at batch 1; inductor then computes
the gathered weights and attention inside the product's loops).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = ["SMALL_MATMUL_MACS", "FusableLinear"]

#: up to this many multiply-adds (per learner, under vmap) a compiled layer is a broadcast sum
SMALL_MATMUL_MACS = 1 << 16


class FusableLinear(nn.Linear):
    """``nn.Linear`` (the same parameters and state dict); inside ``torch.compile`` and at most
    ``SMALL_MATMUL_MACS`` multiply-adds, ``(x[..., :, None] * W^T).sum(-2) + b``; else ``F.linear``."""

    def forward(self, x: Tensor) -> Tensor:
        # eagerly (the common call) the compiling check alone decides, before any shape arithmetic
        if torch.compiler.is_compiling() and math.prod(x.shape) * self.out_features <= SMALL_MATMUL_MACS:
            y = (x.unsqueeze(-1) * self.weight.t()).sum(-2)
            return y if self.bias is None else y + self.bias
        return F.linear(x, self.weight, self.bias)
