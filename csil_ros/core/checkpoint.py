"""
Atomic learner checkpoints: write to a temporary file, fsync, rename over the old one.

A crash at any moment leaves either the previous checkpoint or the new one, never a torn file
(the failure of LeRobot PR 4562). The state holds only tensors and plain containers, so it is
loaded with torch.load(weights_only=True), which cannot execute code.
"""

import os
from pathlib import Path
import pickle
import tempfile

from csil_ros.core.formats import foreign_format
import torch

ZIP_MAGIC = b'PK\x03\x04'
UNPICKLER_ERROR = 'WeightsUnpickler error:'  # torch's reason follows this in its message


def _replace_atomically(path, write) -> Path:
    """
    Call write(handle) on a fresh file beside path, sync it, then rename it over path.

    A reader (or a restart after a crash) sees the old file or the whole new one, never half.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as handle:
            write(handle)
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


def replace_file(path, data: bytes) -> Path:
    """Write bytes to path atomically (a policy file, progress.json) and return the path."""
    return _replace_atomically(path, lambda handle: handle.write(data))


def save_checkpoint(path, state: dict) -> Path:
    """Write state to path atomically and return the path."""
    return _replace_atomically(path, lambda handle: torch.save(state, handle))


def load_checkpoint(path) -> dict:
    """
    Read a checkpoint written by save_checkpoint; never unpickles arbitrary objects.

    Raise ValueError for a file that is not one: torch's weights-only loader refuses any
    object other than tensors and plain containers before creating it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no checkpoint at {path}')
    with open(path, 'rb') as handle:
        head = handle.read(8)
    if not head.startswith(ZIP_MAGIC):  # what torch.save writes; a bare pickle is not read
        raise ValueError(f'{path} is not a csil_ros checkpoint '
                         f'({foreign_format(head) or "not a zip archive"}): refused unread')
    try:
        state = torch.load(path, map_location='cpu', weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as err:
        text = str(err)
        reason = (text.split(UNPICKLER_ERROR, 1)[1].strip().split('\n')[0].split('. ')[0]
                  if UNPICKLER_ERROR in text else text.strip().split('\n')[0])
        raise ValueError(f'{path} is not a csil_ros checkpoint of tensors and plain '
                         f'containers: refused ({reason})') from None
    if not isinstance(state, dict):
        raise ValueError(f'{path} holds a {type(state).__name__}, not a checkpoint dict')
    return state
