"""
Count the matrix-multiply FLOPs that a piece of PyTorch code executes.

torch.utils.flop_counter.FlopCounterMode tracks modules with hooks that fail under the nested
autograd.grad(create_graph=True) of CSIL's Jacobian penalty, so this mode counts at the
dispatcher with the same per-operator formulas (its flop_registry) and no module tracking.
"""

import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry


class MatmulFlopCounter(TorchDispatchMode):
    """Accumulate FLOPs (2 per multiply-add) of mm, addmm, bmm, baddbmm and friends."""

    def __init__(self):
        super().__init__()
        self.flops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.flops += formula(*args, **kwargs, out_val=out)
        return out


def count_flops(fn) -> int:
    """Run fn() once and return the matmul FLOPs it executed."""
    with MatmulFlopCounter() as counter:
        fn()
    return counter.flops


def matmul_gflops(size: int = 1024, seconds: float = 2.0, dtype=torch.float32) -> float:
    """
    Measure this machine's float32 square-GEMM peak in GFLOP/s (the roofline).

    The best of five short trials, so that a moment of contention does not lower the roofline
    and flatter the fraction measured against it.
    """
    a = torch.randn(size, size, dtype=dtype)
    b = torch.randn(size, size, dtype=dtype)
    for _ in range(3):
        a @ b
    best = 0.0
    for _ in range(5):
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / 5:
            a @ b
            count += 1
        best = max(best, 2.0 * size ** 3 * count / (time.perf_counter() - start) / 1e9)
    return best
