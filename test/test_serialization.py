"""Policy bytes: round trips, and every malformed or mismatching input refused clearly."""

import json
import pickle
import struct

from core_fixtures import ACTION_DIM, OBS_DIM, ready_learner
from csil_ros.core.serialization import (policy_from_bytes, policy_info, policy_to_bytes,
                                         PolicyFormatError)
import pytest
from safetensors.torch import save as st_save
import torch


@pytest.fixture(scope='module')
def learner():
    return ready_learner('csil')


def _header(data):
    (length,) = struct.unpack('<Q', data[:8])
    return json.loads(data[8:8 + length]), data[8 + length:]


def _with_header(header, body):
    raw = json.dumps(header).encode()
    return struct.pack('<Q', len(raw)) + raw + body


def test_round_trip_gives_identical_actions(learner):
    data = learner.export_policy(version=7)
    policy, info = policy_from_bytes(data)
    assert (info.version, info.step, info.obs_dim, info.action_dim) == (
        7, learner.counters['updates'], OBS_DIM, ACTION_DIM)
    policy.variance_dtype = learner.policy.variance_dtype  # a compute setting, not serialised
    obs = torch.randn(16, OBS_DIM)
    with torch.no_grad():
        ours, theirs = learner.policy(obs), policy(obs)
    assert torch.equal(ours.loc, theirs.loc) and torch.equal(ours.scale, theirs.scale)
    assert torch.equal(policy.normalizer.mean, learner.policy.normalizer.mean)


def test_round_trip_of_the_mlp_policy():
    mlp = ready_learner('csil_mlp').policy
    policy, info = policy_from_bytes(policy_to_bytes(mlp, 1, 0))
    assert info.config.kind == 'mlp' and type(policy) is type(mlp)


@pytest.mark.parametrize('cut', [0, 5, 100, -1])
def test_truncated_bytes_are_refused(learner, cut):
    data = learner.export_policy(1)
    with pytest.raises(PolicyFormatError, match='truncated|unreadable|JSON'):
        policy_from_bytes(data[:cut] if cut >= 0 else data[:-3])


def test_foreign_safetensors_are_refused():
    data = st_save({'w': torch.zeros(3)}, metadata={'format': 'pt'})
    with pytest.raises(PolicyFormatError, match='not a csil_ros policy'):
        policy_from_bytes(data)


def test_pickle_payload_is_refused():
    payload = pickle.dumps({'weights': torch.zeros(2)})
    with pytest.raises(PolicyFormatError):
        policy_from_bytes(payload)


def test_wrong_architecture_is_refused(learner):
    data = learner.export_policy(1)
    expected = policy_info(data).architecture()
    expected['action_dim'] = ACTION_DIM + 1
    with pytest.raises(PolicyFormatError, match='architecture differs'):
        policy_from_bytes(data, expected_architecture=expected)


def test_shapes_that_contradict_the_architecture_are_refused(learner):
    header, body = _header(learner.export_policy(1))
    arch = json.loads(header['__metadata__']['architecture'])
    arch['obs_dim'] = OBS_DIM + 2
    header['__metadata__']['architecture'] = json.dumps(arch)
    with pytest.raises(PolicyFormatError, match='do not match the architecture'):
        policy_from_bytes(_with_header(header, body))


def test_nan_weights_are_refused(learner):
    state = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    state['loc_weights'][0, 0] = float('nan')
    learner_copy = ready_learner('csil')
    learner_copy.policy.load_state_dict(state)
    with pytest.raises(PolicyFormatError, match='NaN or inf'):
        policy_from_bytes(learner_copy.export_policy(1))


def test_tampered_tensor_bytes_fail_the_hash(learner):
    data = bytearray(learner.export_policy(1))
    data[-1] ^= 0x01
    with pytest.raises(PolicyFormatError, match='sha256'):
        policy_from_bytes(bytes(data))
