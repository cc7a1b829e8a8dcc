"""Where the core computes: device choice, CPU threads, and the host a run ran on."""

import platform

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


def cpu_model() -> str:
    """Return the CPU's model name (/proc/cpuinfo on Linux, else platform's), or ''."""
    try:
        with open('/proc/cpuinfo') as cpuinfo:
            for line in cpuinfo:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def host_numerics(device: torch.device, variance: torch.dtype | None) -> dict:
    """
    Return what a run's numbers depend on besides its seed and settings.

    The same seed and settings give the same numbers on another host only with the same torch
    build and, where the HetStat variance ran in bf16, the same CPU instruction set. variance:
    the HetStat variance GEMM's dtype, None for the other policy kinds.
    """
    return {'torch': torch.__version__, 'device': str(device), 'cpu': cpu_model(),
            'native_bf16': native_bf16_matmul(device),
            'hetstat_variance': None if variance is None else str(variance).split('.')[-1]}
