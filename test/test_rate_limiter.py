"""The samples-per-insert limiter: the bound, its waits, and the pacing number it publishes."""

import threading
import time

from csil_ros.core.rate_limiter import RateLimiter
import pytest


def _worker(limiter, done, timeout=0.05):
    """Update whenever allowed until the limiter closes; record (inserts, updates) after each."""
    while True:
        if not limiter.await_can_update(timeout):
            if limiter.closed:
                return
            continue
        limiter.updated()
        done.append((limiter.inserts, limiter.updates))


def test_first_update_at_min_transitions_then_one_per_transition():
    limiter = RateLimiter(1.0, min_online_transitions=5)
    assert [limiter.allowed_updates(i) for i in range(9)] == [0, 0, 0, 0, 0, 1, 2, 3, 4]
    assert limiter.accept_until() == 5  # r = 1, tolerance 0: the warm-up, then lockstep


@pytest.mark.parametrize('ratio', [0.1, 0.25, 0.3, 1.0, 1.5, 3.0, 7.0, 1e-3, 1e6])
def test_needed_is_the_inverse_of_allowed(ratio):
    limiter = RateLimiter(ratio, min_online_transitions=10)
    for updates in range(1, 200):
        needed = limiter.inserts_needed(updates)
        assert limiter.allowed_updates(needed) >= updates
        assert limiter.allowed_updates(needed - 1) < updates


def test_fractional_ratio_updates_every_few_transitions():
    limiter = RateLimiter(0.25, min_online_transitions=4)
    assert [limiter.allowed_updates(i) for i in range(4, 16)] == [
        0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3]
    # No deadlock: a producer paced by accept_until always reaches the next update.
    assert limiter.accept_until() == limiter.inserts_needed(1) == 7


def test_accept_until_leads_by_the_tolerance():
    limiter = RateLimiter(2.0, min_online_transitions=10, insert_tolerance=6)
    limiter.insert(10)
    assert limiter.accept_until() == 10 + 6
    limiter.updated(2)  # both updates of the 10th transition
    assert limiter.accept_until() == 11 + 6
    assert not limiter.can_update()


def test_insert_never_blocks_even_with_a_stalled_worker():
    limiter = RateLimiter(1.0, min_online_transitions=1)
    start = time.monotonic()
    for _ in range(100_000):
        limiter.insert()
    assert time.monotonic() - start < 20.0  # ~0.1 s here; a blocked insert would never end
    assert limiter.inserts == 100_000 and limiter.updates == 0
    assert limiter.accept_until() == 1  # the producer would be told to wait, not blocked


@pytest.mark.parametrize('ratio', [0.5, 1.0, 4.0])
def test_ratio_held_under_a_fast_producer(ratio):
    limiter = RateLimiter(ratio, min_online_transitions=20)
    done = []
    worker = threading.Thread(target=_worker, args=(limiter, done))
    worker.start()
    for _ in range(50):
        limiter.insert(20)  # bursts, faster than the worker
    deadline = time.monotonic() + 10.0
    while limiter.updates < limiter.allowed_updates(1000) and time.monotonic() < deadline:
        time.sleep(0.01)
    limiter.close()
    worker.join(timeout=5.0)
    assert not worker.is_alive()
    assert limiter.updates == limiter.allowed_updates(1000) == int(ratio * 981)
    assert all(updates <= limiter.allowed_updates(inserts) for inserts, updates in done)


def test_ratio_held_under_a_slow_producer():
    limiter = RateLimiter(2.0, min_online_transitions=3)
    done = []
    worker = threading.Thread(target=_worker, args=(limiter, done))
    worker.start()
    for _ in range(30):
        limiter.insert()
        time.sleep(0.005)  # the worker waits on each transition
    deadline = time.monotonic() + 10.0  # the worker catches up (a loaded host may stall it)
    while limiter.updates < limiter.allowed_updates(30) and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.05)  # and goes no further
    limiter.close()
    worker.join(timeout=5.0)
    assert limiter.updates == limiter.allowed_updates(30) == 56
    # Every update happened with the data it needed, never ahead of it.
    assert all(updates <= limiter.allowed_updates(inserts) for inserts, updates in done)


def test_insert_wakes_a_waiting_worker_at_once():
    limiter = RateLimiter(1.0, min_online_transitions=1)
    woke = []
    waiter = threading.Thread(
        target=lambda: woke.append((limiter.await_can_update(10.0), time.monotonic())))
    waiter.start()
    time.sleep(0.1)
    assert not woke
    inserted = time.monotonic()
    limiter.insert()
    waiter.join(timeout=5.0)
    assert woke[0][0] is True
    assert woke[0][1] - inserted < 5.0  # at once, not at the wait's 10 s timeout


def test_wait_times_out_without_data():
    limiter = RateLimiter(1.0, min_online_transitions=2)
    limiter.insert()
    start = time.monotonic()
    assert limiter.await_can_update(0.1) is False
    assert 0.09 <= time.monotonic() - start < 5.0
    assert limiter.await_can_update(0.0) is False
    limiter.insert()
    assert limiter.await_can_update(0.0) is True


def test_close_releases_every_waiter():
    limiter = RateLimiter(1.0, min_online_transitions=1)
    results = []
    waiters = [threading.Thread(target=lambda: results.append(limiter.await_can_update()))
               for _ in range(3)]
    for waiter in waiters:
        waiter.start()
    time.sleep(0.1)
    limiter.close()
    for waiter in waiters:
        waiter.join(timeout=5.0)
        assert not waiter.is_alive()
    assert results == [False, False, False]
    limiter.insert(10)
    assert limiter.await_can_update(1.0) is False  # closed for good


def test_resumed_counts_and_bad_settings():
    limiter = RateLimiter(1.0, min_online_transitions=10, inserts=50, updates=40)
    assert limiter.state() == {'inserts': 50, 'updates': 40}
    assert limiter.can_update() and limiter.accept_until() == 50  # one update owed
    limiter.updated()
    assert not limiter.can_update() and limiter.accept_until() == 51
    for bad in ({'updates_per_transition': 0.0}, {'updates_per_transition': float('inf')},
                {'min_online_transitions': 0}, {'insert_tolerance': -1}):
        args = {'updates_per_transition': 1.0, 'min_online_transitions': 1, **bad}
        with pytest.raises(ValueError):
            RateLimiter(**args)
