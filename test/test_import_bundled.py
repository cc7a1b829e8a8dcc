"""
The push contract on the demonstration bag the MuJoCo bridge records (sim_bridge/bags).

The velocity actuators track their command within a control step, so a correctly aligned
(s, a, s') has a matching the joint velocities of s', not those of s.
"""

import shutil

from csil_ros.core.data import DemonstrationSet
from csil_ros.importer.cli import main
from import_fixtures import PUSH_CONTRACT, REPO
import numpy as np
import pytest

BUNDLED = REPO / 'sim_bridge' / 'bags' / 'push_demos_mcap'


def test_bundled_push_demonstrations_import_causally_aligned(tmp_path, capsys):
    if not (BUNDLED / 'metadata.yaml').is_file():
        pytest.skip(f'no bundled demonstration bag at {BUNDLED} (the sim_bridge recorder '
                    f'writes it)')
    bag = tmp_path / BUNDLED.name
    shutil.copytree(BUNDLED, bag)
    output = tmp_path / 'push.safetensors'
    rc = main([str(bag), '--contract', str(PUSH_CONTRACT), '-o', str(output), '--quiet'])
    out, err = capsys.readouterr()
    assert rc == 0, err
    data = DemonstrationSet.load(output)
    events = [episode['event'] for episode in data.metadata['episodes']]
    assert '  dropped or changed:\n    nothing' in out
    assert len(data.observation) == sum(event['steps'] for event in events)
    assert list(data.terminal[~data.next_action_valid]) == [e['terminated'] for e in events]
    command = data.action * 2.0  # rad/s: the contract's bounds are [-2, 2]
    for joint in range(3):
        after = np.corrcoef(command[:, joint], data.next_observation[:, 3 + joint])[0, 1]
        before = np.corrcoef(command[:, joint], data.observation[:, 3 + joint])[0, 1]
        assert after > 0.99 and before < after - 0.05, (joint, after, before)
