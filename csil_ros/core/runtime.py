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
