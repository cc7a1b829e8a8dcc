"""Replay stores: FIFO ring semantics, growth, sampling, round trips; the demo data set file."""

from core_fixtures import random_demos
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.replay import OnlineReplay
import numpy as np
import pytest
import torch


def _add(buffer, start, count):
    values = np.arange(start, start + count, dtype=np.float32)
    obs = np.repeat(values[:, None], 2, 1)
    buffer.add(obs, values[:, None], values, obs + 0.5, np.zeros(count))


def test_ring_buffer_is_fifo_and_grows_to_capacity():
    buffer = OnlineReplay(2, 1, capacity=10_000)
    _add(buffer, 0, 5000)
    assert len(buffer) == 5000 and buffer.inserted == 5000
    _add(buffer, 5000, 7000)
    assert len(buffer) == 10_000 and buffer.inserted == 12_000
    held = set(buffer.state_dict()['columns']['reward'].tolist())
    assert held == {float(v) for v in range(2000, 12_000)}, 'the oldest 2000 were evicted'


def test_state_dict_keeps_insertion_order_across_wraparound():
    buffer = OnlineReplay(2, 1, capacity=7)
    _add(buffer, 0, 10)
    order = buffer.state_dict()['columns']['reward'].tolist()
    assert order == [3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    copy = OnlineReplay(2, 1, capacity=7)
    copy.load_state_dict(buffer.state_dict())
    assert copy.state_dict()['columns']['reward'].tolist() == order and copy.inserted == 10


def test_sampling_returns_consistent_rows():
    buffer = OnlineReplay(2, 1, capacity=100)
    _add(buffer, 0, 50)
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    assert batch.observation.shape == (64, 2) and batch.discount.shape == (64,)
    assert torch.equal(batch.observation[:, 0], batch.reward)
    assert torch.equal(batch.next_observation, batch.observation + 0.5)


def test_wrong_sizes_and_empty_sampling_are_refused():
    buffer = OnlineReplay(2, 1, capacity=10)
    with pytest.raises(RuntimeError, match='empty'):
        buffer.sample(1, torch.Generator())
    with pytest.raises(ValueError, match='do not match'):
        buffer.add(np.zeros(3), np.zeros(1), 0.0, np.zeros(3), False)


def test_demonstration_set_save_load_round_trip(tmp_path):
    demos = random_demos()
    demos.metadata['source'] = 'test'
    demos.save(tmp_path / 'demos.safetensors')
    loaded = DemonstrationSet.load(tmp_path / 'demos.safetensors')
    for name in ('observation', 'action', 'next_action', 'next_action_valid', 'terminal',
                 'truncated', 'episode_index'):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(demos, name))
    assert loaded.metadata == {'source': 'test'} and loaded.num_episodes == 4
    assert loaded.first_episodes(2).num_episodes == 2


def test_demonstration_set_refuses_bad_data(tmp_path):
    demos = random_demos()
    with pytest.raises(ValueError, match='normalised'):
        DemonstrationSet(**{**_fields(demos), 'action': demos.action * 3})
    bad_obs = demos.observation.copy()
    bad_obs[0, 0] = np.nan
    with pytest.raises(ValueError, match='finite'):
        DemonstrationSet(**{**_fields(demos), 'observation': bad_obs})
    (tmp_path / 'x.safetensors').write_bytes(b'not a file')
    with pytest.raises(Exception):
        DemonstrationSet.load(tmp_path / 'x.safetensors')


def _fields(demos):
    return {name: getattr(demos, name) for name in (
        'observation', 'action', 'next_observation', 'next_action', 'next_action_valid',
        'terminal', 'truncated', 'episode_index')}
