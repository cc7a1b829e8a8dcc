"""Where the core computes: device choice and CPU threads."""

import torch


def resolve_device(requested: str) -> torch.device:
    """Return the torch device for 'cpu', 'cuda' or 'cuda:N'; CUDA only when asked and present."""
    device = torch.device(requested)
    if device.type == 'cuda' and not torch.cuda.is_available():
        raise RuntimeError(f'device {requested!r} was asked for but CUDA is not available here; '
                           f'use device: cpu')
    if device.type not in ('cpu', 'cuda'):
        raise ValueError(f'device must be cpu or cuda[:N], got {requested!r}')
    return device


def set_torch_threads(threads: int) -> None:
    """Set torch's intra-op threads; 0 leaves the default (one per core)."""
    if threads < 0:
        raise ValueError(f'torch_threads must be >= 0, got {threads}')
    if threads:
        torch.set_num_threads(threads)


def native_bf16_matmul(device: torch.device) -> bool:
    """Return whether bf16 matmuls run natively (AMX/AVX512-BF16 CPUs, Ampere+ GPUs)."""
    if device.type == 'cuda':
        return torch.cuda.is_bf16_supported()
    return bool(torch.backends.mkldnn.is_available() and
                torch.ops.mkldnn._is_mkldnn_bf16_supported())


def variance_dtype(setting: str, device: torch.device) -> torch.dtype:
    """Resolve the HetStat variance GEMM precision: 'float32', 'bfloat16' or 'auto'."""
    if setting == 'float32':
        return torch.float32
    if setting == 'bfloat16':
        return torch.bfloat16
    if setting == 'auto':
        return torch.bfloat16 if native_bf16_matmul(device) else torch.float32
    raise ValueError(f"variance_precision must be 'auto', 'float32' or 'bfloat16', "
                     f'got {setting!r}')


def adam(params, lr: float) -> torch.optim.Optimizer:
    """Return Adam with the fused kernel (one pass over all parameters, CPU and CUDA)."""
    return torch.optim.Adam(params, lr=lr, fused=True)
