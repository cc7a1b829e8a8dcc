"""
Atomic learner checkpoints: write to a temporary file, fsync, rename over the old one.

A crash at any moment leaves either the previous checkpoint or the new one, never a torn file
(the failure of LeRobot PR 4562). The state holds only tensors and plain containers, so it is
loaded with torch.load(weights_only=True), which cannot execute code.
"""

import os
from pathlib import Path
import tempfile

import torch


def save_checkpoint(path, state: dict) -> Path:
    """Write state to path atomically and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as handle:
            torch.save(state, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide run folders from their other users
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def load_checkpoint(path) -> dict:
    """Read a checkpoint written by save_checkpoint; never unpickles arbitrary objects."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no checkpoint at {path}')
    return torch.load(path, map_location='cpu', weights_only=True)
