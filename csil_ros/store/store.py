"""
The durable, append-only transition store of the replay node (no ROS: plain files and numpy).

A store is a folder: ``manifest.json`` (format version and row layout), ``lock`` (held with
flock by the one process that has the store open) and segment files (segments.py). Appends go
to the open segment with os.write, which leaves the data in the operating system's page cache
before append() returns: from then on a crash of the process (kill -9, an exception, the OOM
killer) loses nothing. What a power loss or kernel crash can lose is bounded by the fsync
policy: the records written since the last fsync, which happens once `fsync_every` records are
unsynced or the oldest unsynced record is `fsync_period_s` old (checked at each append and at
each sync_if_due() call, which the node makes from a timer), and always when a segment is
sealed and at close(). A full segment is fsynced, renamed to ``.seg`` and the folder fsynced;
sealed segments are never written again.

Opening a store checks every record. A torn tail of the open segment (a partial record, or a
record that is not intact, with everything after it) is cut off and reported in
`recovery_report`; a damaged sealed segment is an error naming the file and byte offset. The
store is never rewritten: recovery only truncates the open segment or seals a full one.
"""

from bisect import bisect_right
from dataclasses import asdict, dataclass, field
import fcntl
import json
import os
from pathlib import Path
import time

from csil_ros.store.segments import (encode, first_bad, parse_name, pread_exact, record_dtype,
                                     scan, segment_name, StoreCorruption)
from csil_ros.store.sequences import RobotSequences
import numpy as np

STORE_FORMAT = 'csil_ros.store/1'
MANIFEST = 'manifest.json'
_READ_FDS = 16  # segments kept open for reading (a history with many small segments)
# Leading scalar columns of a transition row (csil_ros/nodes/README.md, messages.py).
TRANSITION_HEADER = ('robot', 'seq', 'episode', 'step', 'policy_version', 'flags')


class StoreError(Exception):
    """The store cannot be opened or written: wrong layout, in use, or a failed write."""


def layout_label(obs_dim: int, action_dim: int) -> str:
    """Return the column label of a transition row, as the message layout names it."""
    return ','.join(TRANSITION_HEADER + (f'observation:{obs_dim}', f'action:{action_dim}',
                                         f'next_observation:{obs_dim}'))


@dataclass
class RecoveryReport:
    """What opening the store found and repaired."""

    segments: int = 0  # segment files found
    records: int = 0  # intact records kept
    truncated_file: str = ''  # the open segment whose tail was cut ('' if none)
    truncated_offset: int = -1  # byte offset of the cut
    truncated_bytes: int = 0  # bytes removed
    truncated_records: int = 0  # records removed, a partial one included
    intact_after_cut: int = 0  # of those, records that looked intact (lost with the tear)
    reason: str = ''  # why the tail was cut
    sealed: list = field(default_factory=list)  # full open segments sealed while opening

    def as_dict(self) -> dict:
        """Return the report as a JSON-serialisable dict."""
        return asdict(self)

    def summary(self) -> str:
        """Return one line for a log."""
        text = f'{self.records} records in {self.segments} segments'
        if self.truncated_file:
            text += (f'; cut a torn tail of {self.truncated_bytes} bytes '
                     f'({self.truncated_records} records, {self.intact_after_cut} of them '
                     f'intact-looking) at byte {self.truncated_offset} of '
                     f'{self.truncated_file}: {self.reason}')
        return text


@dataclass
class _Segment:
    first_seq: int  # replay_seq of its first record
    count: int  # records in it
    path: Path  # current file name
    sealed: bool  # renamed to .seg, never written again


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class TransitionStore:
    """Append-only, checksummed, crash-safe storage of transition rows numbered by replay_seq."""

    def __init__(self, path, obs_dim: int, action_dim: int, fsync_every: int = 1000,
                 fsync_period_s: float = 1.0, segment_records: int = 65536):
        """
        Open (creating if needed) the store in folder `path` and recover it.

        fsync_every: records; fsync once this many are unsynced (0: no count limit).
        fsync_period_s: seconds; fsync once the oldest unsynced record is this old (0: none).
        segment_records: records per segment before it is sealed.
        """
        if segment_records < 1:
            raise ValueError(f'segment_records must be >= 1, got {segment_records}')
        self.path = Path(path)
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.width = len(TRANSITION_HEADER) + 2 * self.obs_dim + self.action_dim
        self.label = layout_label(self.obs_dim, self.action_dim)
        self.fsync_every, self.fsync_period_s = int(fsync_every), float(fsync_period_s)
        self.segment_records = int(segment_records)
        self._dtype = record_dtype(self.width)
        self._segments = []  # _Segment in replay_seq order; only the last may be open
        self._firsts = []  # their first_seq, for bisect
        self._read_fds = {}  # first_seq -> read-only descriptor
        self._write_fd = None  # append descriptor of the open segment
        self._unsynced, self._unsynced_since = 0, 0.0
        self.robots = RobotSequences()
        self.recovery_report = RecoveryReport()
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock_fd = os.open(self.path / 'lock', os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self._check_manifest()
            self._recover()
        except BlockingIOError:
            os.close(self._lock_fd)
            raise StoreError(f'the store {self.path} is open in another process') from None
        except BaseException:
            self._release()
            raise

    @property
    def last_seq(self) -> int:
        """Return the replay_seq of the newest record (0 when empty)."""
        return self._segments[-1].first_seq + self._segments[-1].count - 1 if self._segments \
            else 0

    @property
    def unsynced(self) -> int:
        """Return the records written since the last fsync (what a power loss could lose)."""
        return self._unsynced

    @property
    def count(self) -> int:
        """Return the number of stored records (replay_seqs are 1..count, no holes)."""
        return self.last_seq

    def _manifest(self) -> dict:
        return {'format': STORE_FORMAT, 'obs_dim': self.obs_dim, 'action_dim': self.action_dim,
                'columns': self.label, 'record_bytes': self._dtype.itemsize}

    def _check_manifest(self):
        path = self.path / MANIFEST
        if not path.exists():
            if any(parse_name(p.name) for p in self.path.iterdir()):
                raise StoreError(f'{self.path} holds segment files but no {MANIFEST}: not '
                                 f'opened, as its layout is unknown')
            partial = path.with_name(MANIFEST + '.partial')
            with open(partial, 'w', encoding='utf-8') as handle:
                json.dump(self._manifest(), handle, indent=1, sort_keys=True)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(partial, path)
            _fsync_dir(self.path)
            return
        try:
            found = json.loads(path.read_text(encoding='utf-8'))
        except (OSError, ValueError) as err:
            raise StoreError(f'cannot read {path}: {err}') from None
        if not isinstance(found, dict) or found.get('format') != STORE_FORMAT:
            given = found.get('format') if isinstance(found, dict) else found
            raise StoreError(f'{path}: format {given!r}, expected {STORE_FORMAT!r}')
        if found.get('columns') != self.label or found.get('record_bytes') != self._dtype.itemsize:
            raise StoreError(
                f'the store {self.path} holds rows of layout {found.get("columns")!r} '
                f'(obs_dim {found.get("obs_dim")}, action_dim {found.get("action_dim")}), but '
                f'this one has {self.label!r} (obs_dim {self.obs_dim}, action_dim '
                f'{self.action_dim}): use another store folder or the matching contract')

    def _recover(self):
        report = self.recovery_report
        found = sorted((parsed, p) for p in self.path.iterdir()
                       if (parsed := parse_name(p.name)) is not None)
        report.segments = len(found)
        for index, ((first, sealed), path) in enumerate(found):
            if first != self.last_seq + 1:
                raise StoreCorruption(f'{path}: starts at replay_seq {first}, but the segments '
                                      f'before it end at {self.last_seq}')
            if not sealed and index != len(found) - 1:
                raise StoreCorruption(f'{path}: an open segment is followed by '
                                      f'{found[index + 1][1].name}')
            result = scan(path, first, self._dtype,
                          lambda records: self.robots.record(records['row']))
            if result.bad_offset >= 0 and sealed:
                raise StoreCorruption(
                    f'{path}: record at byte offset {result.bad_offset} is damaged '
                    f'({result.reason}); a sealed segment was fsynced before sealing, so '
                    f'this is corruption, not a torn write: the store is not opened')
            if result.bad_offset >= 0:
                self._truncate(path, result)
            self._add(_Segment(first, result.intact, path, sealed))
        report.records = self.last_seq
        last = self._segments[-1] if self._segments else None
        if last is not None and not last.sealed:
            self._write_fd = os.open(last.path, os.O_WRONLY | os.O_APPEND)
            if last.count >= self.segment_records:
                report.sealed.append(last.path.name)
                self._seal()

    def _truncate(self, path, result):
        report = self.recovery_report
        report.truncated_file, report.truncated_offset = str(path), result.bad_offset
        report.truncated_bytes = result.size - result.bad_offset
        report.truncated_records = -(-report.truncated_bytes // self._dtype.itemsize)
        report.intact_after_cut, report.reason = result.intact_after, result.reason
        fd = os.open(path, os.O_WRONLY)
        try:
            os.ftruncate(fd, result.bad_offset)
            os.fsync(fd)
        finally:
            os.close(fd)

    def _add(self, segment):
        self._segments.append(segment)
        self._firsts.append(segment.first_seq)

    def _start_segment(self):
        first = self.last_seq + 1
        path = self.path / segment_name(first, sealed=False)
        self._write_fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o644)
        _fsync_dir(self.path)  # the new file's name survives a power loss with its data
        self._add(_Segment(first, 0, path, sealed=False))

    def _seal(self):
        segment = self._segments[-1]
        os.fsync(self._write_fd)
        os.close(self._write_fd)
        self._write_fd = None
        sealed = segment.path.with_name(segment_name(segment.first_seq, sealed=True))
        os.rename(segment.path, sealed)
        _fsync_dir(self.path)
        segment.path, segment.sealed = sealed, True
        self._unsynced = 0

    def _write(self, data: bytes):
        segment = self._segments[-1]
        start = segment.count * self._dtype.itemsize
        view, done = memoryview(data), 0
        try:
            while done < len(data):
                done += os.write(self._write_fd, view[done:])
        except OSError as err:
            # A failed write (disk full) may leave part of a record: cut back to the last whole
            # record so the next append and the next recovery see an intact segment.
            os.ftruncate(self._write_fd, start)
            raise StoreError(f'cannot append to {segment.path}: {err}') from err

    def append(self, rows) -> np.ndarray:
        """Store (N, width) float64 rows; return their replay_seqs (int64) once written."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self.width:
            raise ValueError(f'rows of shape {rows.shape}, expected (N, {self.width})')
        first, done = self.last_seq + 1, 0
        while done < len(rows):
            if self._write_fd is None:
                self._start_segment()
            segment = self._segments[-1]
            take = min(len(rows) - done, self.segment_records - segment.count)
            self._write(encode(segment.first_seq + segment.count, rows[done:done + take],
                               self._dtype))
            if not self._unsynced:
                self._unsynced_since = time.monotonic()
            segment.count += take
            self._unsynced += take
            done += take
            self.robots.record(rows[done - take:done])
            if segment.count >= self.segment_records:
                self._seal()
        self.sync_if_due()
        return np.arange(first, first + len(rows), dtype=np.int64)

    def sync_if_due(self) -> bool:
        """Fsync the open segment if the policy asks for it now; return True if it did."""
        if not self._unsynced:
            return False
        due = (self.fsync_every and self._unsynced >= self.fsync_every) or (
            self.fsync_period_s and time.monotonic() - self._unsynced_since >= self.fsync_period_s)
        if due:
            self.sync()
        return bool(due)

    def sync(self) -> None:
        """Fsync the open segment now."""
        if self._write_fd is not None and self._unsynced:
            os.fsync(self._write_fd)
        self._unsynced = 0

    def _read_fd(self, segment) -> int:
        fd = self._read_fds.pop(segment.first_seq, None)
        if fd is None:  # a descriptor stays valid when its file is renamed by sealing
            if len(self._read_fds) >= _READ_FDS:
                os.close(self._read_fds.pop(next(iter(self._read_fds))))
            fd = os.open(segment.path, os.O_RDONLY)
        self._read_fds[segment.first_seq] = fd  # last used last: the first is the oldest
        return fd

    def read_after(self, seq: int, limit: int):
        """Return (replay_seqs int64 (n,), rows float64 (n, width)): up to `limit` after `seq`."""
        start = max(int(seq), 0) + 1
        end = min(self.last_seq, start + max(int(limit), 0) - 1)
        seqs, rows = [], []
        index = bisect_right(self._firsts, start) - 1
        while start <= end:
            segment = self._segments[index]
            skip = start - segment.first_seq
            take = min(segment.count - skip, end - start + 1)
            offset = skip * self._dtype.itemsize
            data = pread_exact(self._read_fd(segment), take * self._dtype.itemsize, offset)
            records = np.frombuffer(data, self._dtype, count=len(data) // self._dtype.itemsize)
            bad, reason = first_bad(records, start)
            if bad < take:
                raise StoreCorruption(f'{segment.path}: record at byte offset '
                                      f'{offset + bad * self._dtype.itemsize} is damaged '
                                      f'({reason or "missing"})')
            seqs.append(records['seq'].astype(np.int64))
            rows.append(records['row'])
            start += take
            index += 1
        if not seqs:
            return np.zeros(0, dtype=np.int64), np.zeros((0, self.width))
        return np.concatenate(seqs), np.concatenate(rows)

    def _release(self):
        for fd in self._read_fds.values():
            os.close(fd)
        self._read_fds = {}
        if self._write_fd is not None:
            os.close(self._write_fd)
            self._write_fd = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def close(self) -> None:
        """Fsync what is unsynced and release the store; further calls do nothing."""
        if self._lock_fd is None:
            return
        try:
            if self._write_fd is not None:
                os.fsync(self._write_fd)
        finally:
            self._release()

    def __enter__(self):
        """Return the open store."""
        return self

    def __exit__(self, *exc):
        """Close the store."""
        self.close()
