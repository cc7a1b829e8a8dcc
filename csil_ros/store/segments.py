"""
Segment files of the transition store: fixed-size records, each with its own checksum.

A record is ``replay_seq`` (uint64), the transition row (width float64), a CRC32 of those bytes
(uint32) and a constant marker (uint32), all little-endian, so a record is 16 + 8 * width bytes
and the n-th record of a segment starts at byte n * size. A segment is named by the replay_seq
of its first record: ``segment-<first_seq, 20 digits>.open`` while it is appended to,
``segment-<first_seq>.seg`` once sealed (fsynced, then renamed). Records inside a segment carry
consecutive replay_seqs, so a record that is intact but in the wrong place is caught too.
"""

from dataclasses import dataclass
import os
import re
import zlib

import numpy as np

MARKER = 0x4C495343  # b'CSIL' read as a little-endian uint32: tells records from zeros
OPEN_SUFFIX = '.open'
SEALED_SUFFIX = '.seg'
_NAME = re.compile(r'^segment-(\d{20})\.(open|seg)$')
_SCAN_RECORDS = 8192  # records read and checked per chunk during recovery


class StoreCorruption(Exception):
    """A record that is not intact where the store's guarantees say it must be; names the file."""


def record_dtype(width: int) -> np.dtype:
    """Return the numpy structured dtype of one record of a `width`-column row."""
    return np.dtype([('seq', '<u8'), ('row', '<f8', (width,)), ('crc', '<u4'),
                     ('marker', '<u4')])


def segment_name(first_seq: int, sealed: bool) -> str:
    """Return the file name of the segment whose first record has replay_seq `first_seq`."""
    return f'segment-{first_seq:020d}{SEALED_SUFFIX if sealed else OPEN_SUFFIX}'


def parse_name(name: str):
    """Return (first_seq, sealed) for a segment file name, or None for any other file."""
    match = _NAME.match(name)
    if match is None:
        return None
    return int(match.group(1)), match.group(2) == 'seg'


def _checksums(records: np.ndarray) -> np.ndarray:
    """Return the CRC32 of each record's replay_seq and row bytes."""
    raw = records.view(np.uint8).reshape(len(records), records.dtype.itemsize)
    body = records.dtype.itemsize - 8  # everything but crc and marker
    return np.fromiter((zlib.crc32(raw[i, :body]) for i in range(len(records))),
                       dtype=np.uint32, count=len(records))


def encode(first_seq: int, rows: np.ndarray, dtype: np.dtype) -> bytes:
    """Return the bytes of records numbered first_seq, first_seq + 1, ... for `rows`."""
    records = np.zeros(len(rows), dtype)
    records['seq'] = np.arange(first_seq, first_seq + len(rows), dtype=np.uint64)
    records['row'] = rows
    records['marker'] = MARKER
    records['crc'] = _checksums(records)
    return records.tobytes()


def first_bad(records: np.ndarray, first_seq: int):
    """
    Return (index, reason) of the first record that is not intact, or (len(records), '').

    A record is intact when its marker and checksum are right and its replay_seq is first_seq
    plus its index.
    """
    expected = np.arange(first_seq, first_seq + len(records), dtype=np.uint64)
    problems = [(records['marker'] != MARKER, 'no record marker'),
                (_checksums(records) != records['crc'], 'checksum mismatch'),
                (records['seq'] != expected, 'replay_seq out of order')]
    index, reason = len(records), ''
    for bad, text in problems:
        found = np.flatnonzero(bad)
        if found.size and found[0] < index:
            index, reason = int(found[0]), text
    if reason == 'replay_seq out of order':
        reason = (f'replay_seq {int(records["seq"][index])} where '
                  f'{first_seq + index} was expected')
    return index, reason


@dataclass
class ScanResult:
    """What a pass over one segment file found."""

    intact: int  # leading intact records
    size: int  # file size in bytes
    bad_offset: int  # byte offset of the first record that is not intact; -1 if none
    reason: str  # why that record is not intact ('' if none)
    intact_after: int  # intact-looking records after the bad one (dropped with it)


def pread_exact(fd: int, size: int, offset: int) -> bytes:
    """Read `size` bytes at `offset`, looping over short reads; fewer only at end of file."""
    parts, done = [], 0
    while done < size:
        part = os.pread(fd, size - done, offset + done)
        if not part:
            break
        parts.append(part)
        done += len(part)
    return b''.join(parts)


def scan(path, first_seq: int, dtype: np.dtype, visit) -> ScanResult:
    """Check every record of a segment in order; pass each intact chunk to visit(records)."""
    size, intact = os.path.getsize(path), 0
    fd = os.open(path, os.O_RDONLY)
    try:
        while True:
            data = pread_exact(fd, _SCAN_RECORDS * dtype.itemsize, intact * dtype.itemsize)
            whole = len(data) // dtype.itemsize
            records = np.frombuffer(data, dtype, count=whole)
            index, reason = first_bad(records, first_seq + intact)
            if index:
                visit(records[:index])
            intact += index
            if index < whole:
                break
            if len(data) < _SCAN_RECORDS * dtype.itemsize:
                if len(data) > whole * dtype.itemsize:
                    reason = f'partial record of {len(data) - whole * dtype.itemsize} bytes'
                    break
                return ScanResult(intact, size, -1, '', 0)
        start = (intact + 1) * dtype.itemsize  # the records after the bad one
        after = max(size - start, 0) // dtype.itemsize
        looks_intact = 0
        if after:
            rest = np.frombuffer(pread_exact(fd, after * dtype.itemsize, start), dtype)
            looks_intact = int(np.count_nonzero(
                (rest['marker'] == MARKER) & (_checksums(rest) == rest['crc'])))
        return ScanResult(intact, size, intact * dtype.itemsize, reason, looks_intact)
    finally:
        os.close(fd)
