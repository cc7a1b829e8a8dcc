"""
The contracts on the demonstration bags the MuJoCo bridge records (sim_bridge/bags).

The velocity actuators track their command within a control step, so a correctly aligned
(s, a, s') has a matching the joint velocities of s', not those of s.
"""

import json
import shutil

from csil_ros.core.data import DemonstrationSet
from csil_ros.importer.cli import main
from import_fixtures import PUSH_CONTRACT, REPO
import numpy as np
import pytest
from sim_bridge.tasks import EXPERT_DIR, make_task
from sim_bridge.tasks.locomotion import GYM_IDS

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


LOCOMOTION_BAGS = sorted(p for p in (REPO / 'sim_bridge' / 'bags').glob('*_demos_mcap')
                         if p.name.removesuffix('_demos_mcap') in GYM_IDS)


@pytest.mark.parametrize('bundled', LOCOMOTION_BAGS, ids=[p.name for p in LOCOMOTION_BAGS])
def test_bundled_locomotion_bag_imports_25_expert_episodes_that_replay(bundled, tmp_path):
    task = bundled.name.removesuffix('_demos_mcap')
    bag = tmp_path / bundled.name
    shutil.copytree(bundled, bag)
    output = tmp_path / f'{task}.safetensors'
    contract = REPO / 'config' / 'contracts' / f'{task}.yaml'
    assert main([str(bag), '--contract', str(contract), '-o', str(output), '--quiet']) == 0
    data = DemonstrationSet.load(output)
    assert data.num_episodes == 25
    events = [episode['event'] for episode in data.metadata['episodes']]
    assert len(data.observation) == sum(event['steps'] for event in events)
    record = json.loads((EXPERT_DIR / f'{task}.json').read_text())
    mean_return = np.mean([event['return'] for event in events])
    assert mean_return > 0.8 * record['expert_return_mean'], (mean_return, record)
    # The recorder's first episode starts from reset(seed=0); its imported actions drive the
    # env again (the first 50 steps: contact dynamics amplify float32 rounding later on).
    env = make_task(task)
    observation, _ = env.reset(seed=0)
    first = np.flatnonzero(data.episode_index == 0)[:50]
    replayed = []
    for action in data.action[first]:
        replayed.append(observation)
        observation = env.step(action)[0]
    np.testing.assert_allclose(data.observation[first], np.array(replayed), atol=1e-3)
