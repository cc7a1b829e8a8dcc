"""
The replay node's transition store: numbering, recovery of torn tails, refusals, kill -9.

Run as a program (``python test/test_replay_store.py append DIR SEED``) this file is the writer
that the kill -9 test starts and kills: it appends forever and prints each acknowledged seq.
"""

import json
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import time

from csil_ros.store import StoreCorruption, StoreError, TransitionStore
import numpy as np
import pytest

OBS, ACT = 3, 2
WIDTH = 6 + 2 * OBS + ACT
REPO = Path(__file__).resolve().parents[1]


def expected_rows(first, count, robot=0):
    """Return rows whose every value follows from the replay_seq they will be stored under."""
    seqs = np.arange(first, first + count, dtype=np.float64)
    rows = seqs[:, None] * 1000.0 + np.arange(WIDTH) / 8.0
    rows[:, 0] = robot
    rows[:, 1] = seqs - 1  # the robot's own counter: one robot, nothing lost
    return rows


def segments(path):
    """Return the segment file names of a store folder, sorted."""
    return sorted(p.name for p in Path(path).iterdir() if p.name.startswith('segment-'))


def open_store(path, **kwargs):
    """Open a store with the layout of these tests."""
    return TransitionStore(path, OBS, ACT, **kwargs)


def test_round_trip_across_segments(tmp_path):
    with open_store(tmp_path, segment_records=5) as store:
        assert (store.last_seq, store.count) == (0, 0)
        assert store.append(expected_rows(1, 3)).tolist() == [1, 2, 3]
        assert store.append(expected_rows(4, 9)).tolist() == list(range(4, 13))
        assert store.append(np.zeros((0, WIDTH))).tolist() == []
        assert (store.last_seq, store.count) == (12, 12)
        seqs, rows = store.read_after(0, 100)
        assert seqs.tolist() == list(range(1, 13))
        assert np.array_equal(rows, expected_rows(1, 12))
        seqs, rows = store.read_after(3, 6)  # starts inside one segment, ends in the next
        assert seqs.tolist() == list(range(4, 10))
        assert np.array_equal(rows, expected_rows(4, 6))
        assert store.read_after(12, 10)[0].size == 0
        assert store.read_after(-5, 2)[0].tolist() == [1, 2]
        with pytest.raises(ValueError, match='expected'):
            store.append(np.zeros((2, WIDTH + 1)))


def test_many_segments_are_read_with_few_descriptors(tmp_path):
    with open_store(tmp_path, segment_records=2) as store:
        store.append(expected_rows(1, 81))
        before = len(os.listdir('/proc/self/fd'))
        for _ in range(2):
            seqs, rows = store.read_after(0, 100)
            assert seqs.tolist() == list(range(1, 82))
            assert np.array_equal(rows, expected_rows(1, 81))
        assert len(os.listdir('/proc/self/fd')) - before <= 16
    assert len(segments(tmp_path)) == 41


def test_reopen_continues_numbering_and_rebuilds_robots(tmp_path):
    rows = np.concatenate([expected_rows(1, 4, robot=0), expected_rows(5, 3, robot=7)])
    rows[4:, 1] = [0, 1, 5]  # robot 7: seqs 0, 1, then 5 (2, 3, 4 never arrived)
    with open_store(tmp_path, segment_records=4) as store:
        store.append(rows)
    with open_store(tmp_path, segment_records=4) as store:
        assert store.last_seq == 7
        assert store.recovery_report.records == 7
        assert store.recovery_report.truncated_file == ''
        assert store.robots.count == {0: 4, 7: 3}
        assert store.robots.last == {0: 3, 7: 5}
        assert store.robots.gaps == {0: 0, 7: 3}
        assert store.append(expected_rows(8, 2)).tolist() == [8, 9]
        assert np.array_equal(store.read_after(0, 100)[1][:7], rows)


def test_duplicates_restarts_and_gaps(tmp_path):
    with open_store(tmp_path) as store:
        rows = expected_rows(1, 3)  # robot 0, seqs 0, 1, 2
        store.append(rows)
        batch = expected_rows(4, 5)
        batch[:, 1] = [2, 3, 3, 0, 0]  # stored, new, repeated in the batch, restart, repeated
        duplicate = store.robots.duplicates(batch)
        assert duplicate.tolist() == [True, False, True, False, True]
        store.append(batch[~duplicate])
        assert store.robots.restarts == {0: 1}
        assert store.robots.last == {0: 0}
        assert store.robots.count == {0: 5}


def with_seqs(first, seqs, robot=0):
    """Return expected_rows from replay_seq `first` on, with the robot's seq column `seqs`."""
    rows = expected_rows(first, len(seqs), robot)
    rows[:, 1] = seqs
    return rows


def test_resent_rows_fill_gaps_once_and_reopen_rebuilds_them(tmp_path):
    with open_store(tmp_path, segment_records=4) as store:
        store.append(with_seqs(1, [0, 1, 4, 5, 9]))  # 2, 3 and 6, 7, 8 missing
        assert store.robots.gaps == {0: 5} and store.robots.missing(16) == {0: [[2, 3], [6, 8]]}
        batch = with_seqs(6, [3, 3, 7, 5, 10, 2])  # fill, twice, fill, stored, new, fill
        duplicate = store.robots.duplicates(batch)
        assert duplicate.tolist() == [False, True, False, True, False, False]
        store.append(batch[~duplicate])
        assert store.robots.gaps == {0: 2} and store.robots.filled == {0: 3}
        assert store.robots.missing(16) == {0: [[6, 6], [8, 8]]}
        assert store.robots.missing(1) == {0: [[6, 8]]}  # the last shown reaches the end
        assert (store.robots.last, store.robots.count) == ({0: 10}, {0: 9})
        stored = store.read_after(0, 100)[1]
    with open_store(tmp_path, segment_records=4) as store:  # rebuilt from the records
        assert store.robots.missing(16) == {0: [[6, 6], [8, 8]]}
        assert (store.robots.gaps, store.robots.filled) == ({0: 2}, {0: 3})
        assert (store.robots.last, store.robots.count) == ({0: 10}, {0: 9})
        assert store.robots.duplicates(stored).all()  # every stored row again: all refused
        later = with_seqs(10, [8, 6])
        assert not store.robots.duplicates(later).any()
        store.append(later)
        assert store.robots.gaps == {0: 0} and store.robots.missing(16) == {}
        seqs = store.read_after(0, 100)[1][:, 1].astype(int).tolist()
    assert sorted(seqs) == list(range(11))  # each seq once, late ones at later replay_seqs


def test_seq_0_again_is_a_resend_if_equal_and_a_restart_if_not(tmp_path):
    with open_store(tmp_path) as store:
        store.append(with_seqs(1, [0, 1, 3]))
        first = store.read_after(0, 1)[1]
        assert store.robots.duplicates(first).all()  # seq 0 resent: the same row
        restart = with_seqs(4, [0, 1])
        assert not store.robots.duplicates(restart).any()
        store.append(restart)
        assert store.robots.restarts == {0: 1} and store.robots.last == {0: 1}
        assert store.robots.gaps == {0: 1} and store.robots.missing(16) == {}  # seq 2: lost
        assert not store.robots.duplicates(with_seqs(6, [2])).any()  # the new session's 2
    with open_store(tmp_path) as store:
        assert (store.robots.restarts, store.robots.gaps, store.robots.count) == (
            {0: 1}, {0: 1}, {0: 5})
        assert store.robots.duplicates(restart).all()
        store.append(with_seqs(6, [3]))  # the new session goes on where it was
        assert store.robots.last == {0: 3} and store.robots.missing(16) == {0: [[2, 2]]}


def test_torn_tail_is_cut_and_reported(tmp_path):
    with open_store(tmp_path, segment_records=100) as store:
        store.append(expected_rows(1, 10))
        record = (store.width + 2) * 8
    open_file = tmp_path / segments(tmp_path)[-1]
    with open(open_file, 'ab') as handle:
        handle.write(b'\x01' * 40)  # half a record, as a crash in the middle of a write leaves
    with open_store(tmp_path) as store:
        report = store.recovery_report
        assert (report.truncated_bytes, report.truncated_records) == (40, 1)
        assert report.truncated_offset == 10 * record
        assert 'partial record' in report.reason and str(open_file) in report.summary()
        assert store.last_seq == 10
        assert store.append(expected_rows(11, 2)).tolist() == [11, 12]
    os.truncate(open_file, 12 * record - 10)  # cut into the last record
    with open_store(tmp_path) as store:
        assert store.recovery_report.truncated_bytes == record - 10
        assert store.recovery_report.truncated_records == 1
        assert store.last_seq == 11
    data = bytearray(open_file.read_bytes())
    data[10 * record + 20] ^= 0xFF  # flip a bit of the last record's row: bad checksum
    open_file.write_bytes(bytes(data))
    with open_store(tmp_path) as store:
        report = store.recovery_report
        assert (report.truncated_bytes, report.truncated_records) == (record, 1)
        assert report.reason == 'checksum mismatch'
        assert store.last_seq == 10
        assert np.array_equal(store.read_after(0, 100)[1], expected_rows(1, 10))
    with open_store(tmp_path) as store:  # nothing left to repair
        assert store.recovery_report.truncated_file == ''
        assert json.loads(json.dumps(store.recovery_report.as_dict()))['records'] == 10


def test_damaged_sealed_segment_is_refused(tmp_path):
    with open_store(tmp_path, segment_records=4) as store:
        store.append(expected_rows(1, 10))
        record = (store.width + 2) * 8
    sealed = tmp_path / segments(tmp_path)[1]  # records 5..8
    data = bytearray(sealed.read_bytes())
    data[2 * record + 9] ^= 0x10  # the third record
    sealed.write_bytes(bytes(data))
    with pytest.raises(StoreCorruption) as caught:
        open_store(tmp_path)
    assert str(sealed) in str(caught.value)
    assert f'byte offset {2 * record}' in str(caught.value)
    sealed.write_bytes(bytes(data[:2 * record]))  # a sealed segment that is too short
    with pytest.raises(StoreCorruption, match='starts at replay_seq 9'):
        open_store(tmp_path)


def test_other_layout_and_second_opener_are_refused(tmp_path):
    with open_store(tmp_path) as store:
        store.append(expected_rows(1, 2))
        with pytest.raises(StoreError, match='open in another process'):
            open_store(tmp_path)
    with pytest.raises(StoreError, match='obs_dim 3, action_dim 2') as caught:
        TransitionStore(tmp_path, 16, 3)
    assert 'observation:16' in str(caught.value)
    manifest = tmp_path / 'manifest.json'
    manifest.write_text(json.dumps({'format': 'csil_ros.store/0'}))
    with pytest.raises(StoreError, match='csil_ros.store/0'):
        open_store(tmp_path)
    manifest.unlink()
    with pytest.raises(StoreError, match='no manifest.json'):
        open_store(tmp_path)


def test_full_segment_is_sealed_by_rename(tmp_path):
    with open_store(tmp_path, segment_records=4) as store:
        store.append(expected_rows(1, 3))
        inode = (tmp_path / segments(tmp_path)[0]).stat().st_ino
        store.append(expected_rows(4, 6))
        names = segments(tmp_path)
        assert names == ['segment-00000000000000000001.seg', 'segment-00000000000000000005.seg',
                         'segment-00000000000000000009.open']
        assert (tmp_path / names[0]).stat().st_ino == inode  # renamed, not copied
        before = (tmp_path / names[0]).read_bytes()
        store.append(expected_rows(10, 5))
        assert (tmp_path / names[0]).read_bytes() == before
    with open_store(tmp_path, segment_records=2) as store:  # full open segment: sealed on open
        assert store.recovery_report.sealed == ['segment-00000000000000000013.open']
        assert segments(tmp_path)[-1] == 'segment-00000000000000000013.seg'
        assert store.append(expected_rows(15, 1)).tolist() == [15]


def test_fsync_policy(tmp_path):
    with open_store(tmp_path, fsync_every=3, fsync_period_s=0) as store:
        store.append(expected_rows(1, 2))
        assert store.unsynced == 2 and not store.sync_if_due()
        store.append(expected_rows(3, 1))
        assert store.unsynced == 0
    with open_store(tmp_path, fsync_every=0, fsync_period_s=0.2) as store:
        store.append(expected_rows(4, 5))
        assert not store.sync_if_due() and store.unsynced == 5
        time.sleep(0.25)
        assert store.sync_if_due() and store.unsynced == 0


def test_store_imports_no_ros():
    probe = ('import sys, csil_ros.store; print(sorted(m for m in sys.modules if m.startswith('
             '("rclpy", "rosbags", "std_msgs", "rosidl"))))')
    result = subprocess.run([sys.executable, '-c', probe], cwd=REPO, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == '[]'


def test_kill_9_loses_no_acknowledged_record(tmp_path):
    """A writer killed at random moments: every record it acknowledged is there, once, intact."""
    rng = random.Random(5)
    acknowledged, torn = 0, 0
    for round_ in range(10):
        child = subprocess.Popen(
            [sys.executable, __file__, 'append', str(tmp_path), str(round_)], cwd=REPO,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready = child.stdout.readline().split()
        assert ready[:1] == ['ready'], child.stderr.read()
        assert int(ready[1]) >= acknowledged  # the reopened store kept what was acknowledged
        torn += int(ready[2])
        # The kill lands at a random moment of appending, not before the first append: under
        # load (CI) a fixed 20 ms after 'ready' could pass before any acknowledgement.
        first = child.stdout.readline()
        time.sleep(rng.uniform(0.0, 0.28))
        child.send_signal(signal.SIGKILL)
        out, _ = child.communicate(timeout=10)
        assert child.returncode == -signal.SIGKILL
        acks = [int(line) for line in (first + out).split()]
        assert acks, 'the writer acknowledged nothing before the kill'
        acknowledged = max(acknowledged, acks[-1])
    with open_store(tmp_path) as store:
        assert store.last_seq >= acknowledged
        seqs, rows = store.read_after(0, store.last_seq)
    assert seqs.tolist() == list(range(1, len(seqs) + 1))
    assert np.array_equal(rows, expected_rows(1, len(seqs)))
    print(f'{acknowledged} acknowledged, {len(seqs)} stored, {torn} torn tails cut')


def _append_forever(path, seed):
    """Append batches forever (no fsync except at sealing), printing each acknowledged seq."""
    rng = np.random.default_rng(int(seed))
    store = open_store(path, fsync_every=0, fsync_period_s=0, segment_records=300)
    print('ready', store.last_seq, store.recovery_report.truncated_records, flush=True)
    while True:
        count = int(rng.integers(1, 60))
        seqs = store.append(expected_rows(store.last_seq + 1, count))
        print(int(seqs[-1]), flush=True)


if __name__ == '__main__' and sys.argv[1:2] == ['append']:
    _append_forever(*sys.argv[2:4])
