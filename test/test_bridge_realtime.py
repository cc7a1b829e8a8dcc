"""
The bridge node in realtime mode (50 Hz here), in its own process, seen by a plain rclpy client.

It must tick at the rate whether or not commands arrive, hold the last command, count the ticks
without a new one, end episodes at the time limit by itself, and stop cleanly on SIGTERM.
"""

import signal
import time

from bridge_fixtures import running_bridge, stamp_ns
from diagnostic_msgs.msg import DiagnosticStatus
import numpy as np
import pytest
from sim_bridge.tasks import push

RATE_HZ = 50.0


@pytest.fixture(scope='module')
def bridge():
    """Start a realtime bridge and a client; stop it with SIGTERM and check it exits cleanly."""
    with running_bridge(signal.SIGTERM, 'mode:=realtime', f'control_rate_hz:={RATE_HZ}',
                        'diagnostics_period_s:=0.25') as client:
        yield client


def test_ticks_at_the_control_rate_without_commands(bridge):
    count, first = len(bridge.joints), len(bridge.diagnostics)
    bridge.spin_for(2.0)
    spacing = np.diff([stamp_ns(msg) for msg in bridge.joints[count:]]) / 1e9
    # Ticks one period apart, but for the stalls of a loaded host (CI with a run beside it saw
    # 42 of 50 Hz over 2 s): those are counted as skipped periods instead.
    assert np.median(spacing) == pytest.approx(1.0 / RATE_HZ, rel=0.1)
    (_, values, _, start), (_, last, _, end) = bridge.diagnostics[first], bridge.diagnostics[-1]
    ticks = int(last['steps']) - int(values['steps'])
    skipped = int(last['skipped_periods']) - int(values['skipped_periods'])
    assert end - start > 1.0
    assert (ticks + skipped) / (end - start) == pytest.approx(RATE_HZ, rel=0.1)
    assert ticks / (end - start) > 0.5 * RATE_HZ, (ticks, skipped)


def _missed_while(bridge, action, seconds):
    """
    Run ``action`` every ~5 ms for about ``seconds``; return (missed, ticks, stalled).

    missed: the bridge's late-or-missing-command count over the window, ticks: its steps (both
    from its /diagnostics), stalled: the control periods this process slept through (a loaded
    host), in which a streaming controller sends nothing either.
    """
    first = len(bridge.diagnostics)
    deadline = time.monotonic() + seconds
    stalled, before = 0, time.monotonic()
    while time.monotonic() < deadline or (
            len(bridge.diagnostics) - first < 3 and time.monotonic() < deadline + 5.0):
        action()
        bridge.spin_for(0.005)
        now = time.monotonic()
        stalled += max(0, round((now - before) * RATE_HZ) - 1)
        before = now
    inside = bridge.diagnostics[first:]
    assert len(inside) >= 3, 'too few /diagnostics statuses'
    (_, values, *_), (_, last, *_) = inside[0], inside[-1]
    missed = int(last['late_or_missing_commands']) - int(values['late_or_missing_commands'])
    return missed, int(last['steps']) - int(values['steps']), stalled


def test_holds_the_last_command_and_counts_missing_ones(bridge):
    bridge.reset()
    command = [0.4, -0.4, 0.3]
    # A controller streaming commands faster than the rate: hardly any tick lacks a new one
    # (only when this loaded host stalls a process for a period).
    missed, ticks, stalled = _missed_while(bridge, lambda: bridge.send(command), 1.0)
    assert missed <= ticks / 4 + stalled, (missed, ticks, stalled)
    silent = len(bridge.joints)
    # The controller stops: every tick now lacks a new command.
    missed, ticks, _ = _missed_while(bridge, lambda: None, 1.0)
    assert missed >= 0.8 * ticks, (missed, ticks)
    assert bridge.diagnostics[-1][2] == DiagnosticStatus.WARN  # the status says so
    # Zero-order hold: the arm keeps moving at the last command (velocity actuators track it).
    velocities = np.array([msg.velocity for msg in bridge.joints[silent + 5:silent + 15]])
    np.testing.assert_allclose(velocities, np.tile(command, (len(velocities), 1)), atol=0.1)


def test_time_limit_ends_the_episode_and_the_next_starts_one_tick_later(bridge):
    bridge.reset()
    before = bridge.fresh_diagnostics()
    episode = bridge.events[-1]['episode']
    assert bridge.spin_until(lambda: bridge.events[-1]['event'] == 'end', timeout=10.0)
    end = bridge.events[-1]
    assert end['episode'] == episode and end['steps'] == push.MAX_EPISODE_STEPS
    assert end['truncated'] and not end['terminated'] and isinstance(end['success'], bool)
    last = bridge.joints[-1]
    assert bridge.spin_until(lambda: bridge.events[-1]['event'] == 'start')
    assert bridge.events[-1]['episode'] == episode + 1
    assert bridge.spin_until(lambda: stamp_ns(bridge.joints[-1]) > stamp_ns(last))
    gap_s = (stamp_ns(bridge.joints[-1]) - stamp_ns(last)) / 1e9
    skipped = int(bridge.fresh_diagnostics()['skipped_periods']) - int(before['skipped_periods'])
    # One tick later; rcl timers keep their schedule, so a late tick is followed by an early one
    # (and periods a loaded host skipped are counted).
    assert 0 < gap_s < (2.5 + skipped) / RATE_HZ


def _send_bad_commands_while_holding(bridge, command):
    """
    Reset, send ``command``, then three bad ones; return (joint states after them, refused, ended).

    refused: the refusals the newest /diagnostics status counts since before the bad commands;
    ended: whether this episode reached its time limit (2 s at this rate) before the end.
    """
    bridge.reset()
    episode = bridge.events[-1]['episode']
    bridge.send(command)
    bridge.spin_for(0.2)
    before = bridge.fresh_diagnostics()
    for values in ([float('nan'), 0.0, 0.0], [1.0, 2.0], [0.0, float('inf'), 0.0]):
        bridge.send(values)
        bridge.spin_for(0.05)
    seen = len(bridge.joints)
    bridge.spin_for(0.3)
    held = bridge.joints[seen:]
    keys = ('refused_non_finite', 'refused_wrong_length')

    def refused():  # as the newest status counts them (one queued before them may come first)
        return {key: int(bridge.diagnostics[-1][1][key]) - int(before[key]) for key in keys}

    bridge.spin_until(lambda: refused()['refused_non_finite'] >= 2
                      and refused()['refused_wrong_length'] >= 1, 5.0)
    ended = any(e['event'] == 'end' and e['episode'] == episode for e in bridge.events)
    return held, refused(), ended


def test_bad_commands_are_refused_and_the_last_good_one_is_held(bridge):
    command = [0.5, -0.3, 0.2]
    # A host loaded enough to stall this process for the rest of the 2 s episode shows the next
    # episode's start (zero velocity) among the held states; such a try says nothing, so retry.
    for _ in range(3):
        held, refused, ended = _send_bad_commands_while_holding(bridge, command)
        if not ended:
            break
    assert not ended, 'every try outlasted its episode'
    assert refused == {'refused_non_finite': 2, 'refused_wrong_length': 1}
    velocities = np.array([msg.velocity for msg in held])
    assert len(velocities) > 0
    np.testing.assert_allclose(velocities, np.tile(command, (len(velocities), 1)), atol=0.1)
