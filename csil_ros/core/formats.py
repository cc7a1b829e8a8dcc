"""
Name the data that is not safetensors, so that it is refused with a clear reason, unread.

Weights, demonstration sets and policy files are safetensors only: a bounded JSON header and
raw tensors, never code. A Python pickle (or a torch.save zip, which holds one) can run code
when loaded; csil_ros never loads one from a topic or a user file, and says so.
"""


def foreign_format(head: bytes) -> str:
    """
    Return what kind of known non-safetensors data starts with `head` (9+ bytes), or ''.

    Safetensors data starts with its header's length (8 bytes, little-endian) and then the
    JSON header's '{': such bytes are never called foreign, whatever the length's bytes look
    like (a length of 1408 starts 0x80 0x05, as a pickle of protocol 5 does). What is not
    recognised here still goes to the safetensors parser, which runs no code.
    """
    head = bytes(head[:16])
    if head[8:9] == b'{':
        return ''
    if len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return 'a Python pickle'
    if head.startswith(b'PK\x03\x04'):
        return 'a zip archive (as torch.save writes)'
    if head.startswith(b'\x93NUMPY'):
        return 'a NumPy .npy file'
    return ''


def check_not_foreign(head: bytes, source: str) -> None:
    """Raise ValueError naming the format if `head` starts known non-safetensors data."""
    kind = foreign_format(head)
    if kind:
        raise ValueError(f'{source} is {kind}, not safetensors: refused without loading it '
                         '(loading it could run code)')
