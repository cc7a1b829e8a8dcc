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
import shutil
import signal
import subprocess
import sys
import time

from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.serialization import policy_from_bytes, policy_info, PolicyFormatError
from csil_ros.nodes.messages import (bytes_from_message, bytes_message, json_from_message,
                                     LayoutError, MAX_JSON_CHARS, MAX_ROWS, rows_from_message,
                                     rows_message)
from domains import domain_id
import numpy as np
import pytest
from safetensors.numpy import save as save_safetensors
from security_fixtures import MarkerPayload, pickle_payload
from std_msgs.msg import String
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
ROS_ENV = {'ROS_DOMAIN_ID': str(domain_id('security')),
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


def _stacks(process) -> str:
    """Return the output of a process that has not exited, with its stacks; kill it."""
    native = 'none: gdb is not installed here'
    if shutil.which('gdb'):  # a hang in the middleware's teardown has no Python frames
        try:
            gdb = subprocess.run(['gdb', '-p', str(process.pid), '-batch', '-iex',
                                  'set auto-load python-scripts off', '-ex',
                                  'thread apply all bt'], stdin=subprocess.DEVNULL,
                                 capture_output=True, text=True, timeout=120)
            native = gdb.stdout + gdb.stderr
        except subprocess.TimeoutExpired:
            native = 'none: gdb took over 120 s'
    process.send_signal(signal.SIGUSR1)  # csil_ros/nodes/startup.py: every Python thread
    time.sleep(2.0)
    process.kill()
    return (f'{process.communicate()[0]}\n(the Python stacks from SIGUSR1 are just above)\n'
            f'native stacks:\n{native}')


def _outputs_when_exited(processes, timeout) -> list:
    """Return each process's output once all have exited; fail with every one's at timeout."""
    deadline = time.monotonic() + timeout
    outputs = []
    for process in processes:
        try:  # at least a second each: communicate(timeout=0) would not read an exited one
            outputs.append(process.communicate(
                timeout=max(1.0, deadline - time.monotonic()))[0])
        except subprocess.TimeoutExpired:
            outputs.append(None)
    if None not in outputs:
        return outputs
    pytest.fail('\n\n'.join(
        f'{" ".join(process.args)} had not exited after {timeout:g} s:\n{_stacks(process)}'
        if output is None else
        f'{" ".join(process.args)} exited {process.returncode}:\n{output}'
        for process, output in zip(processes, outputs)), pytrace=False)


def test_the_learner_refuses_a_pickle_as_pretrained_policy_or_checkpoint(marker, tmp_path):
    policy = tmp_path / 'pretrained.safetensors'
    policy.write_bytes(pickle_payload(marker))
    resumed = tmp_path / 'resumed'
    resumed.mkdir()
    torch.save({'node': MarkerPayload(marker)}, resumed / 'checkpoint.pt')
    processes = [_learner(tmp_path / 'fresh', pretrained_policy=str(policy)),
                 _learner(resumed)]
    outputs = _outputs_when_exited(processes, timeout=120.0)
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
