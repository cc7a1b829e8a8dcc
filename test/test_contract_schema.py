"""The interface contract: loading, and validation messages that name the bad key."""

import copy

from csil_ros.contract import compile_contract, contract_from_dict, ContractError, load_contract
from csil_ros.contract.schema import DerivedFeature, MessageFeature
from import_fixtures import PUSH_CONTRACT
import numpy as np
import pytest
import yaml


def push_raw():
    return yaml.safe_load(PUSH_CONTRACT.read_text())


def test_push_contract_loads_with_the_documented_layout():
    contract = load_contract(PUSH_CONTRACT)
    assert contract.control_rate_hz == 20.0
    assert contract.alignment.rule == 'hold' and contract.alignment.stamps == 'receive'
    assert contract.topics() == {
        '/joint_states': 'sensor_msgs/msg/JointState',
        '/puck_pose': 'geometry_msgs/msg/PoseStamped',
        '/goal_point': 'geometry_msgs/msg/PointStamped',
        '/command': 'std_msgs/msg/Float64MultiArray',
        '/episode_event': 'std_msgs/msg/String'}
    kinds = [type(f) for f in contract.observation]
    assert kinds == [MessageFeature, MessageFeature, DerivedFeature, MessageFeature,
                     MessageFeature, DerivedFeature, DerivedFeature]
    compiled = compile_contract(contract)
    assert compiled.size == 16
    assert compiled.labels[:3] == [f'joint_position/position.{j}' for j in
                                   ('shoulder_joint', 'elbow_joint', 'wrist_joint')]
    assert compiled.labels[8:12] == ['puck/pose.position.x', 'puck/pose.position.y',
                                     'goal/point.x', 'goal/point.y']
    assert contract.bounds.low == (-2.0,) * 3 and contract.bounds.high == (2.0,) * 3
    assert contract.episodes.mode == 'event' and contract.episodes.terminal_key == 'terminated'


def test_example_contract_loads_and_compiles():
    contract = load_contract(PUSH_CONTRACT.parent / 'example_arm.yaml')
    compiled = compile_contract(contract)
    assert compiled.size == 13 and compiled.action.labels == [
        'action/velocity.shoulder', 'action/velocity.elbow']
    rules = {f.topic: (f.rule, f.stamps) for f in contract.observation
             if isinstance(f, MessageFeature)}
    assert rules['/imu/data'] == ('nearest', 'header')
    assert rules['/tracker/object_pose'] == ('drop', 'header')
    assert contract.action.stamps == 'receive' and contract.episodes.mode == 'flag'


def edited(change):
    raw = copy.deepcopy(push_raw())
    change(raw)
    return raw


@pytest.mark.parametrize('change, expected', [
    (lambda r: r.update(contrl_rate_hz=20), "top level: unknown key 'contrl_rate_hz'"),
    (lambda r: r.pop('control_rate_hz'), 'control_rate_hz: is required'),
    (lambda r: r.update(control_rate_hz=-5), 'control_rate_hz: invalid value -5'),
    (lambda r: r.update(format='csil_ros.contract/9'), 'format: unsupported format'),
    (lambda r: r['alignment'].update(rule='closest'),
     "alignment.rule: must be one of hold, nearest, drop, got 'closest'"),
    (lambda r: r['alignment'].update(tolerance=0.1), "alignment: unknown key 'tolerance'"),
    (lambda r: r['observation'][0].update(fields=['velocity']),
     'observation[0]: needs exactly one of `field`'),
    (lambda r: r['observation'][3].update(type='PoseStamped'),
     'observation[3].type: must be a message type like sensor_msgs/msg/JointState'),
    (lambda r: r['observation'][3].pop('topic'), 'observation[3]: needs exactly one of `topic`'),
    (lambda r: r['observation'][1].update(name='joint_position'),
     "observation[1].name: duplicate feature name 'joint_position'"),
    (lambda r: r['observation'][5].update(difference=['puck', 'elbow']),
     "observation[5]: uses 'elbow', which is not a feature listed before it"),
    (lambda r: r['observation'][5].update(difference=['puck']),
     'observation[5].difference: must name exactly two features'),
    (lambda r: r['observation'][2].update(function='sim_bridge.tasks.push:forward_kinematics'),
     'observation[2].function: invalid value'),
    (lambda r: r['observation'][0].update(scale='big'),
     'observation[0].scale: must be a number or a list of numbers'),
    (lambda r: r['observation'][0].update(joints=[]), 'observation[0].joints: must not be empty'),
    (lambda r: r['observation'][4].update(topic='puck_pose'),
     'topic /puck_pose is declared as geometry_msgs/msg/PoseStamped and as '
     'geometry_msgs/msg/PointStamped'),
    (lambda r: r.update(observation=[]), 'observation: must be a non-empty list'),
    (lambda r: r['action'].update(low=[-2, -2]), 'action.low/high: action bounds need'),
    (lambda r: r['action'].update(high=[2, 2, -3]),
     'action.low/high: action bounds need low < high; violated at dimensions [2]'),
    (lambda r: r['action'].pop('low'), 'action.low: is required'),
    (lambda r: r.pop('action'), 'action: is required'),
    (lambda r: r['episodes'].update(mode='gap'), "episodes.topic: mode 'gap' reads no topic"),
    (lambda r: r.update(episodes={'mode': 'gap'}), 'episodes.gap_s: is required'),
    (lambda r: r.update(episodes={'mode': 'gap', 'gap_s': 0.01}),
     'episodes.gap_s: invalid value 0.01 (must exceed the control period 0.05 s)'),
    (lambda r: r.update(episodes={'mode': 'bag', 'gap_s': 2}),
     "episodes.gap_s: only mode gap takes a gap_s, this is mode 'bag'"),
    (lambda r: r['episodes'].pop('topic'), 'episodes.topic: is required'),
    (lambda r: r['episodes'].update(min_steps=0), 'episodes.min_steps: invalid value 0'),
    (lambda r: r['observation'][0].update(stamps='sometimes'),
     'observation[0].stamps: must be one of receive, header'),
])
def test_invalid_contracts_name_the_bad_key(change, expected):
    with pytest.raises(ContractError) as error:
        contract_from_dict(edited(change), 'push-edited.yaml')
    assert 'contract push-edited.yaml: ' in str(error.value)
    assert expected in str(error.value)


def test_relative_topics_get_a_leading_slash_and_old_type_names_are_normalised():
    raw = edited(lambda r: r['observation'][3].update(type='geometry_msgs/PoseStamped'))
    contract = contract_from_dict(raw)
    assert contract.observation[3].topic == '/puck_pose'
    assert contract.observation[3].msgtype == 'geometry_msgs/msg/PoseStamped'


@pytest.mark.parametrize('change, expected', [
    (lambda r: r['observation'][3].update(fields=['pose.postion.x']),
     "geometry_msgs/msg/Pose has no field 'postion'; its fields are position, orientation"),
    (lambda r: r['observation'][3].update(fields=['header']),
     "expands to 'header.frame_id', which is not numeric"),
    (lambda r: r['observation'][3].update(fields=['pose.position.x[0]']),
     'pose.position.x is a scalar, not an array'),
    (lambda r: r['action'].update(field='data'),
     'data is a variable-length sequence; give the elements to use, e.g. data[0:3]'),
    (lambda r: r['action'].update(field='data[1:]'),
     'the slice needs a non-negative start and an explicit stop'),
    (lambda r: r['action'].update(field='data[0:4]'),
     'action (/command) selects 4 values but low/high give 3 bounds'),
    (lambda r: r['action'].update(field='layout.dim'), 'layout.dim is not an array of numbers'),
    (lambda r: r['observation'][0].update(field='name'),
     "has no numeric array 'name' to select joints from; it has position, velocity, effort"),
    (lambda r: r['observation'][3].update(joints=['a']),
     'selecting by joint names needs a message with a `name` string sequence'),
    (lambda r: r['observation'][3].update(scale=[1, 2, 3]), 'scale has 3 factors for 2 values'),
    (lambda r: r['observation'][2].update(function='no_such_thing'),
     "cannot load no_such_thing: 'no_such_thing' is not a registered derived feature "
     '(registered: push.fingertip_xy'),
    (lambda r: r['observation'][6].update(difference=['goal', 'joint_position']),
     'derived feature goal_from_puck: goal has 2 values and joint_position has 3'),
    (lambda r: r['observation'][3].update(fields=['pose.position.x[', 'x']),
     'is not a field name with an optional [index]'),
])
def test_fields_are_checked_against_the_message_definitions(change, expected):
    contract = contract_from_dict(edited(change), 'push-edited.yaml')
    with pytest.raises(ContractError) as error:
        compiled = compile_contract(contract)
        # Some problems show only when a derived feature first runs.
        compiled.assemble({t: np.zeros((1, v.size)) for t, v in
                           compiled.observation_topics.items()})
    assert expected in str(error.value)


def test_load_contract_reports_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ContractError, match='cannot read contract'):
        load_contract(tmp_path / 'missing.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('observation: [unclosed\n')
    with pytest.raises(ContractError, match='is not valid YAML'):
        load_contract(bad)
    bad.write_text('- just\n- a list\n')
    with pytest.raises(ContractError, match='top level: must be a mapping, got list'):
        load_contract(bad)
