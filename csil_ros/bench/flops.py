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
    """Measure this machine's sustained square-GEMM rate in GFLOP/s (the roofline)."""
    a = torch.randn(size, size, dtype=dtype)
    b = torch.randn(size, size, dtype=dtype)
    for _ in range(3):
        a @ b
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return 2.0 * size ** 3 * count / (time.perf_counter() - start) / 1e9
