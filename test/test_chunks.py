"""Action chunks in the core: the chunk converter, the learner with H * d actions, the loop."""

import json

from core_fixtures import ACTION_DIM, OBS_DIM, random_demos, small_config
from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.chunks import (ActionQueue, chunk_action_dim, chunk_demonstrations,
                                  chunk_discount, ChunkAssembler, step_action_dim)
from csil_ros.core.config import MIN_VAR, PolicyConfig
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.learning import Learner
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import (policy_from_bytes, policy_info, policy_to_bytes,
                                         PolicyFormatError)
from csil_ros.core.spaces import coherent_alpha, max_coherent_reward, uniform_prior_log_prob
from csil_ros.reference.loop import load_config, main
from csil_ros.reference.rollouts import run_episode
import numpy as np
import pytest
from sim_bridge.tasks import make_task
from test_reference_loop import _config
import torch


def _episode(steps, terminal, seed=0, obs_dim=2, action_dim=2):
    """Return one episode whose observation t is [t, ...] and action t is t / 100 + dim / 1000."""
    rng = np.random.default_rng(seed)
    obs = np.arange(steps + 1, dtype=np.float32)[:, None] + np.zeros(obs_dim, np.float32)
    obs[:, 1:] = rng.normal(size=(steps + 1, obs_dim - 1))
    act = (np.arange(steps)[:, None] / 100 + np.arange(action_dim) / 1000).astype(np.float32)
    return {'observations': obs, 'actions': act, 'terminal': terminal}


def _stream(assembler, episode, number=0, stream=0, rewards=None):
    steps = len(episode['actions'])
    end = np.arange(steps) == steps - 1
    return assembler.add(
        np.full(steps, stream), np.full(steps, number), np.arange(steps),
        episode['observations'][:-1], episode['actions'],
        np.zeros(steps) if rewards is None else rewards, episode['observations'][1:],
        end & episode['terminal'], end & (not episode['terminal']))


def test_chunks_of_one_are_the_per_step_transitions_exactly():
    demos = random_demos(episodes=5, steps=17)
    chunked = chunk_demonstrations(demos, 1)
    for name in ('observation', 'action', 'next_observation', 'next_action',
                 'next_action_valid', 'terminal', 'truncated', 'episode_index'):
        expected, got = getattr(demos, name), getattr(chunked, name)
        assert got.dtype == expected.dtype and np.array_equal(got, expected), name
    online = ChunkAssembler(1, OBS_DIM, ACTION_DIM, gamma=0.9)
    rng = np.random.default_rng(3)
    rewards = rng.normal(size=len(demos.action)).astype(np.float32)
    steps = np.concatenate([np.arange(n) for n in np.bincount(demos.episode_index)])
    out = online.add(np.zeros(len(steps)), demos.episode_index, steps, demos.observation,
                     demos.action, rewards, demos.next_observation, demos.terminal,
                     demos.truncated)
    assert np.array_equal(out.action, demos.action) and np.array_equal(out.reward, rewards)
    assert np.array_equal(out.observation, demos.observation)
    assert np.array_equal(out.next_observation, demos.next_observation)
    assert np.array_equal(out.terminal, demos.terminal)
    assert online.counts['dropped'] == online.counts['padded'] == 0


def test_windows_stride_one_truncation_drops_the_cut_ones():
    episode = _episode(6, terminal=False)
    assembler = ChunkAssembler(3, 2, 2)
    out = _stream(assembler, episode)
    assert out.start.tolist() == [0, 1, 2, 3]
    obs, act = episode['observations'], episode['actions']
    for row, t in enumerate(out.start):
        np.testing.assert_array_equal(out.observation[row], obs[t])
        np.testing.assert_array_equal(out.action[row], act[t:t + 3].reshape(-1))
        np.testing.assert_array_equal(out.next_observation[row], obs[t + 3])
    assert not out.terminal.any() and out.truncated.tolist() == [False, False, False, True]
    assert assembler.counts['dropped'] == 2 and assembler.counts['padded'] == 0


def test_windows_reaching_a_terminal_state_repeat_the_last_action():
    episode = _episode(5, terminal=True)
    assembler = ChunkAssembler(3, 2, 2)
    out = _stream(assembler, episode)
    act = episode['actions']
    assert out.start.tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(out.action[3], np.concatenate([act[3], act[4], act[4]]))
    np.testing.assert_array_equal(out.action[4], np.concatenate([act[4]] * 3))
    assert out.terminal.tolist() == [False, False, True, True, True]
    for row in (2, 3, 4):
        np.testing.assert_array_equal(out.next_observation[row], episode['observations'][5])
    assert assembler.counts['padded'] == 2 and assembler.counts['dropped'] == 0
    short = _stream(ChunkAssembler(8, 2, 2), _episode(2, terminal=True))
    assert short.start.tolist() == [0, 1] and short.terminal.all()


def test_rewards_within_a_chunk_are_discounted_per_step():
    episode = _episode(4, terminal=True)
    out = _stream(ChunkAssembler(3, 2, 2, gamma=0.5), episode,
                  rewards=np.array([1.0, 2.0, 4.0, 8.0]))
    assert out.reward.tolist() == [1 + 1 + 1, 2 + 2 + 2, 4 + 4, 8]


def test_streams_interleave_and_a_missing_step_or_a_new_episode_cuts_the_window():
    first, second = _episode(5, False, seed=1), _episode(5, False, seed=2)
    apart = ChunkAssembler(2, 2, 2)
    expected = [_stream(apart, first, stream=0), _stream(apart, second, stream=1)]
    mixed = ChunkAssembler(2, 2, 2)
    outs = {0: [], 1: []}
    for t in range(5):
        for stream, episode in ((0, first), (1, second)):
            end = t == 4
            out = mixed.add([stream], [0], [t], episode['observations'][t:t + 1],
                            episode['actions'][t:t + 1], [0.0],
                            episode['observations'][t + 1:t + 2], [False], [end])
            outs[stream].append(out.action)
    for stream in (0, 1):
        np.testing.assert_array_equal(np.concatenate(outs[stream]), expected[stream].action)
    gap = ChunkAssembler(2, 2, 2)
    rows = [0, 1, 3, 4]  # step 2 never arrived
    out = gap.add(np.zeros(4), np.zeros(4), rows, first['observations'][rows],
                  first['actions'][rows], np.zeros(4), first['observations'][1:][rows],
                  np.zeros(4, bool), [False, False, False, True])
    assert out.start.tolist() == [0, 3] and gap.counts['dropped'] == 2
    unfinished = ChunkAssembler(3, 2, 2)
    unfinished.add([0, 0], [7, 7], [0, 1], first['observations'][:2], first['actions'][:2],
                   [0, 0], first['observations'][1:3], [False, False], [False, False])
    out = _stream(unfinished, second, number=8)
    assert out.episode.tolist() == [8, 8, 8] and unfinished.counts['dropped'] == 2 + 2


def test_demonstration_chunks_carry_the_next_chunk_for_sarsa():
    demos = transitions_from_episodes([_episode(7, False), _episode(5, True, seed=1)])
    chunked = chunk_demonstrations(demos, 3)
    assert chunked.action_dim == 3 * 2 and chunked.metadata['chunk'] == 3
    assert chunked.episode_index.tolist() == [0] * 5 + [1] * 5
    valid = chunked.next_action_valid.tolist()
    assert valid == [True, True, False, False, False] + [True, True, False, False, False]
    np.testing.assert_array_equal(chunked.next_action[0], chunked.action[3])
    np.testing.assert_array_equal(chunked.next_action[6], chunked.action[9])  # padded one
    assert chunked.truncated.tolist() == [False] * 4 + [True] + [False] * 5
    assert chunked.terminal.tolist() == [False] * 5 + [False, False, True, True, True]
    with pytest.raises(ValueError, match='long enough'):
        chunk_demonstrations(transitions_from_episodes([_episode(3, False)]), 4)


def test_derived_sizes_and_the_chunk_discount_are_validated():
    assert chunk_discount(0.99, 4) == pytest.approx(0.99 ** 4) and chunk_discount(0.9, 1) == 0.9
    assert chunk_action_dim(3, 8) == 24 and step_action_dim(24, 8) == 3
    for bad in (lambda: chunk_discount(1.0, 2), lambda: chunk_discount(0.9, 0),
                lambda: step_action_dim(10, 4), lambda: chunk_action_dim(3, 1.5),
                lambda: PolicyConfig(chunk=0)):
        with pytest.raises(ValueError):
            bad()


def test_action_queue_runs_a_chunk_then_asks_again():
    queue = ActionQueue(2)
    assert queue.boundary and queue.pop() is None
    assert queue.start(np.arange(6)).tolist() == [0, 1]
    assert queue.pop().tolist() == [2, 3] and not queue.boundary
    assert queue.clear() == 1 and queue.boundary
    with pytest.raises(ValueError, match='whole number'):
        queue.start(np.arange(5))


def _chunk_config(chunk=4, method='csil'):
    config = small_config(method)
    config.policy.chunk = chunk
    return config


def test_a_learner_with_chunks_of_four_pretrains_and_updates_on_the_extended_action():
    demos = chunk_demonstrations(random_demos(), 4)
    dim = chunk_action_dim(ACTION_DIM, 4)
    learner = Learner(OBS_DIM, dim, _chunk_config(), demos)
    s = learner.settings
    assert s.alpha == coherent_alpha(4 * ACTION_DIM) == 1 / 8
    assert s.prior_log_prob == uniform_prior_log_prob(8)
    assert s.gamma == pytest.approx(0.99 ** 4)
    assert s.max_value == pytest.approx(max_coherent_reward(MIN_VAR) / (1 - 0.99 ** 4))
    learner.pretrain_policy(progress=False)
    learner.start_finetuning()
    learner.pretrain_critic(progress=False)
    rng = np.random.default_rng(0)
    learner.online_replay.add(rng.normal(size=(100, OBS_DIM)),
                              np.tanh(rng.normal(size=(100, dim))), np.zeros(100),
                              rng.normal(size=(100, OBS_DIM)), np.zeros(100, bool))
    for _ in range(3):
        metrics = learner.update()
        assert np.isfinite(float(metrics['critic_loss']))
    assert learner.act(np.zeros(OBS_DIM)).shape == (dim,)
    _, info = policy_from_bytes(learner.export_policy(2))
    assert info.chunk == 4 and info.step_action_dim == ACTION_DIM and info.action_dim == dim
    with pytest.raises(ValueError, match='multiple'):
        Learner(OBS_DIM, 6, _chunk_config(method='sac'))


def test_serialized_policies_carry_the_chunk_and_a_receiver_refuses_another():
    config = PolicyConfig(hidden_sizes=(16, 16), num_features=16, chunk=8)
    policy = build_policy(5, 24, config)
    data = policy_to_bytes(policy, 3, 7)
    restored, info = policy_from_bytes(data, expected_architecture={
        'obs_dim': 5, 'action_dim': 24, 'policy': config.to_dict()})
    assert info.chunk == 8 and info.step_action_dim == 3 and info.version == 3
    assert info.architecture()['policy']['chunk'] == 8
    with torch.no_grad():
        obs = torch.zeros(1, 5)
        assert torch.equal(restored(obs).mode(), policy.eval()(obs).mode())
    one = PolicyConfig(hidden_sizes=(16, 16), num_features=16)
    with pytest.raises(PolicyFormatError, match='architecture differs'):
        policy_from_bytes(data, {'obs_dim': 5, 'action_dim': 24, 'policy': one.to_dict()})
    odd = policy_to_bytes(build_policy(5, 10, PolicyConfig(hidden_sizes=(16, 16),
                                                           num_features=16, chunk=4)), 1, 0)
    with pytest.raises(PolicyFormatError, match='multiple'):
        policy_info(odd)


def test_rollouts_execute_chunks_open_loop():
    env = make_task('push')
    seen = []

    def act(obs):
        seen.append(obs)
        return np.tile(np.float32([0.1, -0.2, 0.3]) * (len(seen) % 3), 4)
    episode, stats = run_episode(env, act, seed=0)
    steps = stats['length']
    assert len(seen) == -(-steps // 4)
    for t in range(steps):
        np.testing.assert_array_equal(episode['actions'][t],
                                      np.float32([0.1, -0.2, 0.3]) * ((t // 4 + 1) % 3))
        if t % 4 == 0:
            np.testing.assert_array_equal(seen[t // 4], episode['observations'][t])


def test_the_reference_loop_runs_with_chunks_of_four(tmp_path, capsys):
    run_dir = tmp_path / 'run'
    assert main(['--config', _config(tmp_path), '--run-dir', str(run_dir), '--chunk', '4',
                 '--task', 'push', '--demo-episodes', '2', '--env-steps', '300',
                 '--eval-every', '150', '--eval-episodes', '2', '--threads', '1',
                 '--no-progress']) == 0
    summary = json.loads((run_dir / 'metrics.json').read_text())
    assert summary['env_steps'] == 300 and summary['updates'] == 201  # from env step 100 on
    assert summary['config']['learner']['policy']['chunk'] == 4
    info = policy_info((run_dir / 'policy.safetensors').read_bytes())
    assert (info.chunk, info.action_dim, info.step_action_dim) == (4, 12, 3)
    replay = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['online_replay']
    assert replay['inserted'] == 3 * (100 - 3)  # three 100-step episodes, 3 cut windows each
    actions = replay['columns']['action'].numpy()
    np.testing.assert_array_equal(actions[1:97, :9], actions[:96, 3:])  # stride-1 windows
    assert 'BC:' in capsys.readouterr().out


def test_the_chunk_option_is_validated(tmp_path, capsys):
    assert load_config(_config(tmp_path), {'chunk': 8}).learner.policy.chunk == 8
    assert main(['--config', _config(tmp_path), '--chunk', '0']) == 2
    assert 'chunk must be an integer >= 1' in capsys.readouterr().err
