"""
The replay node killed with SIGKILL while transitions stream in, restarted on the same store.

A row is acknowledged when it appears on /csil/replay/stream: the node streams a row only after
the store's append returned (csil_ros/nodes/README.md, Replay store). Round after round this
test feeds numbered rows, kills the node at a random moment, restarts it, and in the end reads
the whole store back through a request: every acknowledged row is there once, in order, equal
to what was sent. Rows that were sent but never acknowledged (in flight when the node died) are
missing, never duplicated: this test's client does not resend them. A policy node does, from the
replay's status, and test_replay_crash_recovery.py checks that it then loses nothing.
"""

import random
import signal
import time

import numpy as np
from test_replay_node import Client, make_demonstrations, ReplayProcess, transition

ROUNDS = 4


def test_kill_9_of_the_replay_node_loses_no_acknowledged_row(tmp_path):
    make_demonstrations(tmp_path / 'demos.safetensors')  # the layout: 4-d obs, 2-d action
    store = (f'store_dir:={tmp_path / "store"}',
             f'demonstrations:={tmp_path / "demos.safetensors"}')
    rng, pause = np.random.default_rng(3), random.Random(7)
    sent, acknowledged, seq = {}, set(), 0
    client = Client()
    try:
        for round_ in range(ROUNDS + 1):
            process = ReplayProcess(*store, 'status_period_s:=0.2', 'segment_records:=50',
                                    'fsync_every_records:=0')
            client.connect()
            if round_ == ROUNDS:
                break
            client.stream.clear()
            deadline = time.monotonic() + pause.uniform(0.5, 1.5)
            while time.monotonic() < deadline:  # batches of 1..5 rows, as fast as it goes
                batch = [transition(0, seq + k, rng) for k in range(int(rng.integers(1, 6)))]
                for row in batch:
                    sent[int(row[1])] = row
                seq += len(batch)
                client.send(np.stack(batch))
                client.spin_until(lambda: False, timeout=0.005)
            process.process.kill()
            assert process.process.wait(timeout=10.0) == -signal.SIGKILL
            client.spin_until(lambda: False, timeout=0.2)  # what was streamed before the kill
            acknowledged |= {int(row[2]) for row in client.stream_rows()}
            client.statuses.clear()
        status = client.statuses[-1]
        assert status['stored'] >= len(acknowledged) > 0
        client.stream.clear()
        client.request(0)
        assert client.spin_until(lambda: len(client.stream_rows()) >= status['stored'])
        client.spin_until(lambda: False, timeout=0.5)
        rows = client.stream_rows()
    finally:
        client.close()
        process.stop(signal.SIGINT)
    assert rows[:, 0].tolist() == list(range(1, len(rows) + 1))  # replay_seq: no gap, no twice
    seqs = rows[:, 2].astype(int).tolist()
    assert seqs == sorted(set(seqs))  # each transition once, in the order it was sent
    assert acknowledged <= set(seqs)  # nothing acknowledged is missing
    for row in rows:
        assert np.array_equal(row[1:], sent[int(row[2])])
    print(f'{len(sent)} sent, {len(acknowledged)} acknowledged, {len(seqs)} stored over '
          f'{ROUNDS} kills')
