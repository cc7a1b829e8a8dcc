"""
The locomotion contracts (config/contracts/<task>.yaml) give each Gymnasium env's observation.

The bridge's own messages (sim_bridge.messages, what node.py publishes and the recorder writes)
are serialised as over DDS and read back two ways, as rclpy messages (the policy node's
LiveObservation) and as rosbags messages (the importer's decoder); both must give the env's
observation. A recorded bag imports through the contract with the expert's own actions, and
each task's experiment file names its contract and, where its bag is missing, says how to make it.
"""

from csil_ros.contract import compile_contract, contract_from_dict, ContractError, load_contract
from csil_ros.core.config import PolicyConfig
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_to_bytes
from csil_ros.experiment.config_files import CONFIG_DIR
from csil_ros.experiment.runner import load_parameter_file
from csil_ros.importer.cli import import_demonstrations
from csil_ros.importer.typestores import CdrDecoder
from csil_ros.nodes.replay_node import load_demonstrations
import gymnasium
from import_fixtures import JAZZY, REPO
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sim_bridge import recorder
from sim_bridge.messages import command_message, StateMessages
from sim_bridge.tasks import make_task
from sim_bridge.tasks.policy_expert import PolicyExpert
from std_msgs.msg import Float64MultiArray
import torch
import yaml

TASKS = ('hopper', 'halfcheetah', 'walker2d', 'ant')
CONTRACTS = REPO / 'config' / 'contracts'
STEPS = 40  # random control steps per task, with resets where an episode ends


@pytest.fixture(autouse=True, scope='module')
def one_thread():
    """Keep torch to one thread (the expert stand-in's inference)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _contract(task):
    return load_contract(CONTRACTS / f'{task}.yaml')


def _both_ways(compiled, builder, state, ns):
    """Return the contract's observation from rclpy-decoded and rosbags-decoded messages."""
    live, bag = {}, {}
    for topic, msg in builder.messages(state, ns):
        name = '/' + topic.name
        if name not in compiled.observation_topics:
            continue
        raw = serialize_message(msg)
        vectorize = compiled.observation_topics[name]
        live[name] = vectorize(deserialize_message(raw, topic.cls))[None]
        bag[name] = vectorize(CdrDecoder(JAZZY, topic.msgtype)(raw))[None]
    assert set(live) == set(compiled.observation_topics)  # the bridge publishes every topic
    return compiled.assemble(live)[0], compiled.assemble(bag)[0]


@pytest.mark.parametrize('task', TASKS)
def test_contract_observation_is_the_envs_observation(task):
    env = make_task(task, seed=5)
    compiled = compile_contract(_contract(task))
    assert compiled.size == env.observation_space.shape[0]
    assert compiled.contract.control_rate_hz == env.control_rate_hz
    builder = StateMessages(env)
    observation, _ = env.reset(seed=5)
    for step in range(STEPS):
        if step:
            observation, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                observation, _ = env.reset()
        for rebuilt in _both_ways(compiled, builder, env.robot_state(), 1_000_000 * step):
            np.testing.assert_allclose(rebuilt.astype(np.float32), observation, rtol=1e-6,
                                       atol=1e-6)


@pytest.mark.parametrize('task', ['hopper', 'walker2d'])
def test_velocities_beyond_ten_are_clipped_as_gymnasium_clips_them(task):
    env = make_task(task, seed=2)
    compiled = compile_contract(_contract(task))
    data = env.unwrapped.data
    qvel = np.where(np.arange(len(data.qvel)) % 2, 25.0, -25.0)
    env.unwrapped.set_state(data.qpos.copy(), qvel)
    observation, *_ = env.step(np.zeros(env.action_space.shape))
    state = env.robot_state()
    assert np.abs(state['joint_velocity']).max() > 10.0  # the messages carry them unclipped
    assert np.sum(np.abs(observation) == 10.0) >= 2
    for rebuilt in _both_ways(compiled, StateMessages(env), state, 0):
        np.testing.assert_allclose(rebuilt.astype(np.float32), observation, rtol=1e-6,
                                   atol=1e-6)


def test_ant_reset_observation_is_gymnasiums_with_its_quaternion_normalised():
    # Gymnasium's reset noise makes the quaternion non-unit; base_pose carries a unit one.
    raw = gymnasium.make('Ant-v5', include_cfrc_ext_in_observation=False)
    env = make_task('ant')
    for seed in range(3):
        expected, _ = raw.reset(seed=seed)
        observation, _ = env.reset(seed=seed)
        assert abs(np.linalg.norm(expected[1:5]) - 1.0) > 1e-3  # the noise really is there
        np.testing.assert_allclose(observation[1:5], expected[1:5] / np.linalg.norm(
            expected[1:5]), rtol=0, atol=1e-7)
        np.testing.assert_array_equal(np.delete(observation, range(1, 5)),
                                      np.delete(expected, range(1, 5)).astype(np.float32))
        # The same state to the physics: the next step matches Gymnasium's own.
        action = np.full(env.action_space.shape, 0.3)
        np.testing.assert_allclose(env.step(action)[0], raw.step(action)[0], rtol=0, atol=1e-6)


@pytest.mark.parametrize('task', TASKS)
def test_action_bounds_are_the_envs_and_the_command_round_trips(task):
    env = make_task(task, seed=0)
    compiled = compile_contract(_contract(task))
    inner = env.unwrapped.action_space  # the env's own (physical) bounds
    np.testing.assert_array_equal(compiled.contract.bounds.low, inner.low)
    np.testing.assert_array_equal(compiled.contract.bounds.high, inner.high)
    rng = np.random.default_rng(0)
    unit = np.concatenate([rng.uniform(-1, 1, (20, inner.shape[0])),
                           -np.ones((1, inner.shape[0])), np.ones((1, inner.shape[0]))])
    for action in unit:
        physical = env.action_bounds.from_unit(action)
        msg = deserialize_message(serialize_message(
            command_message(physical, ','.join(env.joint_names))), Float64MultiArray)
        commanded = compiled.action(msg)
        np.testing.assert_array_equal(commanded, physical)
        np.testing.assert_allclose(compiled.unit_action(commanded), action, rtol=0, atol=1e-12)


@pytest.mark.parametrize('change, expected', [
    (lambda r: r['observation'][1].update(clip=[10.0, -10.0]),
     'observation[1].clip: must be [low, high] with low < high, got [10.0, -10.0]'),
    (lambda r: r['observation'][1].update(clip=10.0), 'observation[1].clip: must be [low, high]'),
    (lambda r: r['observation'][1].update(clip=['a', 'b']),
     'observation[1].clip: must be a number or a list of numbers'),
    (lambda r: r['action'].update(clip=[-1.0, 1.0]), "action: unknown key 'clip'"),
])
def test_invalid_clip_names_the_key(change, expected):
    raw = yaml.safe_load((CONTRACTS / 'hopper.yaml').read_text())
    change(raw)
    with pytest.raises(ContractError, match=expected.replace('[', r'\[').replace(']', r'\]')):
        contract_from_dict(raw, 'hopper-edited.yaml')


def _untrained_expert(task):
    """Return a PolicyExpert of an untrained MLP policy: no SAC expert exists in the tree yet."""
    env = make_task(task)
    torch.manual_seed(0)
    policy = build_policy(env.observation_space.shape[0], env.action_space.shape[0],
                          PolicyConfig(kind='mlp', hidden_sizes=(32, 32)))
    return PolicyExpert(policy_to_bytes(policy, version=1, step=0))


@pytest.mark.parametrize('task, episodes', [('hopper', 3), ('ant', 1)])
def test_recorded_bag_imports_with_the_experts_observations_and_actions(
        task, episodes, tmp_path, monkeypatch, capsys):
    # The recorder rolls out make_expert's policy; an untrained network stands in for the SAC
    # expert (its mode is a deterministic, input-sensitive function of the observation).
    expert = _untrained_expert(task)
    monkeypatch.setattr(recorder, 'make_expert', lambda name, env, style: expert)
    bag = tmp_path / f'{task}_demos_mcap'
    assert recorder.main(['--task', task, '--episodes', str(episodes), '-o', str(bag),
                          '--start-time', '1700000000', '--quiet']) == 0, capsys.readouterr()
    data, report, _ = import_demonstrations([str(bag)], _contract(task), progress=False)
    ends = [episode['event'] for episode in report.kept]
    assert len(ends) == episodes == data.num_episodes
    assert len(data.observation) == sum(end['steps'] for end in ends)
    assert list(data.terminal[~data.next_action_valid]) == [end['terminated'] for end in ends]
    with torch.no_grad():
        acted = expert.policy(torch.as_tensor(data.observation)).mode().numpy()
    # The action imported for each observation is the one the expert chose from it.
    np.testing.assert_allclose(data.action, acted, rtol=0, atol=1e-5)
    within = data.episode_index[1:] == data.episode_index[:-1]
    np.testing.assert_array_equal(data.observation[1:][within], data.next_observation[:-1][within])


@pytest.mark.parametrize('task', TASKS)
def test_experiment_file_uses_the_contract_and_a_missing_bag_says_how_to_record_it(
        task, tmp_path):
    sections = load_parameter_file(CONFIG_DIR / f'experiment_{task}.yaml')
    replay = sections['replay']
    assert sections['sim_bridge']['task'] == task and sections['policy']['contract'] == task
    assert replay['contract'] == task and replay['bags'] == [f'sim_bridge/bags/{task}_demos_mcap']
    replay['bags'] = [str(tmp_path / f'{task}_demos_mcap')]  # not there
    with pytest.raises(ValueError) as error:
        load_demonstrations(replay.get)
    text = str(error.value)
    assert text.startswith(f'no demonstration bag at {tmp_path / f"{task}_demos_mcap"} ')
    assert f'`csil-ros train-expert --task {task}`' in text
    assert (f'`csil-ros record-demos --task {task} --episodes 25 -o '
            f'{tmp_path / f"{task}_demos_mcap"}`') in text
