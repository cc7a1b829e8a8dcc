"""
Action chunks in the node suite.

The policy node's chunk executor, the learner worker's chunk transitions, and a policy node
over real DDS on a lockstep bridge sending H commands per policy call.
"""

import logging
import time

import bridge_fixtures
from bridge_fixtures import BridgeProcess
from csil_ros.core.config import (BCConfig, CriticConfig, CriticPretrainConfig, LearnerConfig,
                                  PolicyConfig, ReplayConfig)
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.policies import build_policy
from csil_ros.core.rate_limiter import RateLimiter
from csil_ros.core.serialization import policy_from_bytes, policy_to_bytes
from csil_ros.core.spaces import ActionBounds
from csil_ros.nodes.chunks import ChunkExecutor
from csil_ros.nodes.learner_parameters import run_paths
from csil_ros.nodes.learner_worker import LearnerWorker, WorkerSettings
from csil_ros.nodes.messages import (bytes_message, EVALUATION, LATCHED_QOS, rows_from_message,
                                     split_rows, STREAM_QOS, transition_row, TRANSITIONS_TOPIC,
                                     TRUNCATED, WEIGHTS_TOPIC)
from csil_ros.nodes.safety import CommandGuard
from domains import domain_id
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters, RosClient, stop_all
from std_msgs.msg import Float64MultiArray, UInt8MultiArray
import torch

DOMAIN_ID = domain_id('chunks')
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'OMP_NUM_THREADS': '1'}
OBS_DIM, ACTION_DIM, CHUNK, STEPS = 16, 3, 4, 100  # push
SMALL = PolicyConfig(kind='mlp', hidden_sizes=(32, 32), chunk=CHUNK)


def chunk_policy(seed):
    """Return a push-sized MLP policy emitting chunks of CHUNK (random init: the mode varies)."""
    torch.manual_seed(seed)
    return build_policy(OBS_DIM, ACTION_DIM * CHUNK, SMALL).eval()


def test_executor_sends_a_chunk_per_policy_call_and_flushes():
    policy, generator = chunk_policy(0), torch.Generator().manual_seed(0)
    executor = ChunkExecutor(ACTION_DIM)
    obs = [np.full(OBS_DIM, k, dtype=np.float32) for k in range(9)]
    sent = [executor.next_action(policy, o, True, generator) for o in obs]
    with torch.no_grad():
        modes = [policy(torch.from_numpy(obs[k])[None]).mode()[0].numpy() for k in (0, 4, 8)]
    assert [called for _, called in sent] == [True, False, False, False] * 2 + [True]
    for t, (action, _) in enumerate(sent):
        np.testing.assert_array_equal(action, modes[t // 4].reshape(CHUNK, ACTION_DIM)[t % 4])
    assert not executor.boundary and executor.flush('safe_behaviour') == 3
    assert executor.boundary and executor.flush('episode_start') == 0
    assert executor.next_action(policy, obs[1], False, generator)[1]
    assert executor.diagnostics() == {'chunk_policy_calls': 4, 'chunk_flushes': 1,
                                      'chunk_flushed_actions': 3}
    with torch.no_grad():
        policy.loc_layer.bias[5] = float('nan')
    executor.flush('safe_behaviour')
    action, called = executor.next_action(policy, obs[0], True, generator)
    assert called and action.shape == (CHUNK * ACTION_DIM,) and executor.boundary
    guard = CommandGuard(ActionBounds((-2.0,) * 3, (2.0,) * 3), 'hold', [0.0], 0.0)
    assert guard.command(action) == (None, None)  # refused whole: the node falls back


def _rows(robot, episode, steps, flags=0, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps + 1, OBS_DIM))
    act = np.tanh(rng.normal(size=(steps, ACTION_DIM)))
    return [np.concatenate(([0.0], transition_row(
        robot, t, episode, t, 1, flags | (TRUNCATED if t == steps - 1 else 0), obs[t], act[t],
        obs[t + 1]))) for t in range(steps)]


class _Logger:
    def __init__(self):
        self.log = logging.getLogger('chunk_worker_test')

    def info(self, text):
        self.log.info(text)

    warning = error = info


def test_learner_worker_learns_chunks_from_interleaved_robots(tmp_path):
    rng = np.random.default_rng(1)
    demos = transitions_from_episodes([
        {'observations': rng.normal(size=(41, OBS_DIM)),
         'actions': np.tanh(rng.normal(size=(40, ACTION_DIM))), 'terminal': False}
        for _ in range(3)])
    config = LearnerConfig(
        policy=PolicyConfig(hidden_sizes=(32, 32), num_features=32, chunk=CHUNK),
        critic=CriticConfig(hidden_size=32), bc=BCConfig(steps=20, batch_size=32),
        critic_pretrain=CriticPretrainConfig(steps=10, batch_size=32),
        replay=ReplayConfig(online_batch_size=32, demo_batch_size=32))
    published = []
    limiter = RateLimiter(1.0, 60)
    worker = LearnerWorker(config, demos, WorkerSettings(
        paths=run_paths(str(tmp_path)), pretrained_policy='', publish_every_updates=10,
        publish_every_s=0.0, checkpoint_every_updates=0, metrics_every=5), limiter,
        published.append, lambda: None, _Logger())
    robot_0, robot_1 = _rows(0, 3, 50, seed=2), _rows(1, 8, 50, seed=3)
    evaluation = _rows(0, 4, 20, flags=EVALUATION, seed=4)
    rows = [row for pair in zip(robot_0, robot_1) for row in pair] + evaluation
    stream = np.stack(rows)
    stream[:, 0] = np.arange(1, len(rows) + 1)  # replay_seq
    worker.start()
    try:
        assert worker.tracker.accept(stream) is None
        deadline = time.monotonic() + 120.0
        while limiter.updates < 5 and worker.is_alive() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert limiter.updates >= 5, worker.error
    finally:
        worker.stop()
        worker.join(timeout=60.0)
    assert worker.error is None
    assert len(worker.learner.online_replay) == 2 * (50 - CHUNK + 1)  # no evaluation rows
    assert worker.learner.online_replay.action_dim == CHUNK * ACTION_DIM
    _, info = policy_from_bytes(published[0])
    assert info.chunk == CHUNK and info.step_action_dim == ACTION_DIM
    assert worker.learner.settings.gamma == pytest.approx(0.99 ** CHUNK)
    _, obs, action, _ = split_rows(np.stack(robot_1)[:, 1:], OBS_DIM, ACTION_DIM)
    held = worker.learner.online_replay.state_dict()['columns']
    first_of_robot_1 = int(np.nonzero(np.all(np.isclose(
        held['observation'].numpy(), obs[0].astype(np.float32)), axis=1))[0][0])
    np.testing.assert_allclose(held['action'][first_of_robot_1].numpy(),
                               action[:CHUNK].reshape(-1), rtol=0, atol=1e-6)


class _Client(RosClient):
    """Publishes weights; records transition rows and the policy node's /diagnostics."""

    def __init__(self):
        super().__init__('chunk_test_client', ROS_ENV)
        self.rows = []
        self.rows_subscription = self.node.create_subscription(
            Float64MultiArray, TRANSITIONS_TOPIC,
            lambda msg: self.rows.extend(rows_from_message(msg, OBS_DIM, ACTION_DIM)),
            STREAM_QOS)
        self.keep_diagnostics()
        self.weights = self.node.create_publisher(UInt8MultiArray, WEIGHTS_TOPIC, LATCHED_QOS)


def test_policy_node_executes_chunks_open_loop_and_swaps_at_chunk_boundaries():
    bridge = BridgeProcess('mode:=lockstep', 'seed:=5', ros_env={
        **bridge_fixtures.ROS_ENV, 'ROS_DOMAIN_ID': str(DOMAIN_ID)})
    policy_node = NodeProcess('csil_ros.nodes.policy_node', ros_parameters(
        'contract:=push', 'robot_id:=0', 'eval_every_steps:=1000000', 'eval_episodes:=2',
        'stale_observation_timeout_s:=5.0', 'diagnostics_period_s:=0.2'), ROS_ENV)
    client = _Client()
    try:
        policies = {v: chunk_policy(v) for v in (1, 2, 3, 4)}
        # No row before this reader matched the node's writer (the node holds rows only until
        # its writer matched a reader, and nothing resends them without a replay node); no row
        # comes before the weights do.
        assert client.spin_until(
            lambda: client.rows_subscription.get_publisher_count() > 0, 60.0), 'no policy node'
        client.weights.publish(bytes_message(policy_to_bytes(policies[1], 1, 0)))
        assert client.spin_until(lambda: len(client.rows) >= 2 * STEPS + 20, 60.0), \
            f'{len(client.rows)} rows'
        for version in (2, 3, 4):  # while collecting
            client.weights.publish(bytes_message(policy_to_bytes(policies[version], version, 0)))
            seen = len(client.rows)
            assert client.spin_until(lambda: len(client.rows) >= seen + 30, 30.0)
        assert client.spin_until(lambda: any(r[4] == 4 for r in client.rows), 30.0)
        name = 'policy: robot 0'
        assert client.spin_until(lambda: name in client.diagnostics, 10.0)
        values = client.diagnostics[name]
    finally:
        client.close()
        codes = list(stop_all({'policy': policy_node, 'bridge': bridge}, timeout=20.0).values())
        output = policy_node.output()
    assert codes == [0, 0] and 'Traceback' not in output, output
    first_copy = {int(row[1]): row for row in reversed(client.rows)}  # by seq, in case resent
    rows = np.stack([first_copy[seq] for seq in sorted(first_copy)])
    columns, obs, action, _ = split_rows(rows, OBS_DIM, ACTION_DIM)
    episode, step = columns['episode'].astype(int), columns['step'].astype(int)
    evaluation = (columns['flags'].astype(int) & EVALUATION) > 0
    assert evaluation[:2 * STEPS].all() and sorted(set(episode[:2 * STEPS])) == [0, 1]
    for row in range(2 * STEPS):  # deterministic: the chunk of the observation it started at
        start = row - step[row] % CHUNK
        with torch.no_grad():
            mode = policies[1](torch.from_numpy(obs[start].astype(np.float32))[None]).mode()
        offset = step[row] % CHUNK
        np.testing.assert_allclose(
            action[row], mode[0, offset * ACTION_DIM:(offset + 1) * ACTION_DIM].numpy(),
            rtol=0, atol=1e-6, err_msg=f'episode {episode[row]} step {step[row]}')
    version = columns['policy_version'].astype(int)
    changed = np.nonzero((version[1:] != version[:-1]) & (episode[1:] == episode[:-1]))[0] + 1
    assert len(changed) >= 2 and np.all(step[changed] % CHUNK == 0), step[changed]
    calls, commands = int(values['chunk_policy_calls']), int(values['commands'])
    episodes = commands // (STEPS + 1) + 2
    assert commands / CHUNK <= calls <= commands / CHUNK + 2 * episodes, (calls, commands)
