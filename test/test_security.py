"""
Nothing from a topic or a file is ever unpickled or executed; message sizes are capped first.

One pickle payload (its loading would create a marker file) is fed as policy bytes, as
demonstration bytes and files, as a learner checkpoint (bare and inside a torch.save zip) and
as a learner's pretrained_policy file: every one is refused with a message naming what it is,
and the marker never appears. (The policy node's refusal of the payload over DDS is in
test_policy_safety.py; the runner's arguments without a shell in test_experiment_faults.py.)
"""

import os
from pathlib import Path
import pickle
import subprocess
import sys

from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.serialization import policy_from_bytes, policy_info, PolicyFormatError
from csil_ros.nodes.messages import (bytes_from_message, bytes_message, json_from_message,
                                     LayoutError, MAX_JSON_CHARS, MAX_ROWS, rows_from_message,
                                     rows_message)
import numpy as np
import pytest
from safetensors.numpy import save as save_safetensors
from security_fixtures import MarkerPayload, pickle_payload
from std_msgs.msg import String
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
ROS_ENV = {'ROS_DOMAIN_ID': str(40 + os.getpid() % 10),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'OMP_NUM_THREADS': '1'}


@pytest.fixture
def marker(tmp_path):
    """Return the marker file's path; after the test it must not exist."""
    path = tmp_path / 'code-ran'
    yield path
    assert not path.exists(), 'the pickle payload was loaded'


def test_the_payload_is_real(tmp_path):
    """Control: pickle.loads of the payload does create the marker."""
    path = tmp_path / 'control'
    pickle.loads(pickle_payload(path))
    assert path.exists()


def test_policy_bytes_refuse_a_pickle(marker):
    for parse in (policy_info, policy_from_bytes):
        with pytest.raises(PolicyFormatError, match='is a Python pickle, not safetensors'):
            parse(pickle_payload(marker))


def test_demonstrations_refuse_a_pickle_as_bytes_and_as_files(marker, tmp_path):
    with pytest.raises(ValueError, match='the message is a Python pickle, not safetensors'):
        DemonstrationSet.from_bytes(pickle_payload(marker))
    bare, zipped = tmp_path / 'bare.safetensors', tmp_path / 'zipped.safetensors'
    bare.write_bytes(pickle_payload(marker))
    torch.save(MarkerPayload(marker), zipped)
    with pytest.raises(ValueError, match='is a Python pickle'):
        DemonstrationSet.load(bare)
    with pytest.raises(ValueError, match='is a zip archive'):
        DemonstrationSet.load(zipped)


def test_checkpoints_are_loaded_weights_only(marker, tmp_path):
    zipped, bare = tmp_path / 'zipped.pt', tmp_path / 'bare.pt'
    torch.save({'learner': MarkerPayload(marker)}, zipped)
    bare.write_bytes(pickle_payload(marker))
    with pytest.raises(ValueError, match='refused .Unsupported global: GLOBAL io.open'):
        load_checkpoint(zipped)
    with pytest.raises(ValueError, match='not a csil_ros checkpoint .a Python pickle.'):
        load_checkpoint(bare)


def _learner(run_dir, **parameters):
    params = run_dir.with_suffix('.yaml')
    params.write_text(yaml.safe_dump({'learner': {'ros__parameters': {
        'run_dir': str(run_dir), **parameters}}}))
    return subprocess.Popen(
        [sys.executable, '-m', 'csil_ros.nodes.learner_node', '--ros-args', '--params-file',
         str(params)], cwd=REPO, env={**os.environ, **ROS_ENV}, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)


def test_the_learner_refuses_a_pickle_as_pretrained_policy_or_checkpoint(marker, tmp_path):
    policy = tmp_path / 'pretrained.safetensors'
    policy.write_bytes(pickle_payload(marker))
    resumed = tmp_path / 'resumed'
    resumed.mkdir()
    torch.save({'node': MarkerPayload(marker)}, resumed / 'checkpoint.pt')
    processes = [_learner(tmp_path / 'fresh', pretrained_policy=str(policy)),
                 _learner(resumed)]
    outputs = [process.communicate(timeout=120)[0] for process in processes]
    assert [process.returncode for process in processes] == [1, 1], outputs
    assert (f'learner: error: pretrained_policy {policy}: policy data is a Python pickle, '
            'not safetensors') in outputs[0]
    assert 'is not a csil_ros checkpoint of tensors and plain containers: refused' in outputs[1]
    assert 'Traceback' not in ''.join(outputs)


def test_message_sizes_are_capped_before_parsing():
    with pytest.raises(LayoutError, match='above the cap of 1000'):
        bytes_from_message(bytes_message(bytes(1001)), cap=1000)
    msg = rows_message(np.zeros((1, 41)), 16, 3)
    msg.layout.dim[0].size = MAX_ROWS + 1  # the claim is checked before the data is read
    with pytest.raises(LayoutError, match=f'above the cap of {MAX_ROWS}'):
        rows_from_message(msg, 16, 3)
    with pytest.raises(ValueError, match=f'above the cap of {MAX_JSON_CHARS}'):
        json_from_message(String(data='{"a": "' + 'x' * MAX_JSON_CHARS + '"}'))


def test_safetensors_whose_length_looks_like_a_pickle_header_are_read(tmp_path):
    """A header of 1408 bytes starts 0x80 0x05, as a protocol-5 pickle does: still safetensors."""
    for size in range(64, 3000):
        data = save_safetensors({'x': np.zeros(1)}, metadata={'pad': 'p' * size})
        if data[:2] == b'\x80\x05':
            break
    assert data[:2] == b'\x80\x05'
    with pytest.raises(PolicyFormatError, match='not a csil_ros policy'):
        policy_info(data)  # parsed as safetensors: the format field is what is missing
