"""
The bundled reach_narrow bag, its contract and its experiment file.

The bag imports through config/contracts/reach_narrow.yaml into the env's own observations
(replaying the imported actions from the recorder's reset gives them again), and the
experiment file runs the task from that bag with the same contract on both sides.
"""

from csil_ros.core.data import DemonstrationSet
from csil_ros.experiment.config_files import CONFIG_DIR
from csil_ros.experiment.runner import load_parameter_file
from csil_ros.importer.cli import main as import_main
from import_fixtures import REPO
import numpy as np
from sim_bridge.tasks import make_task, reach

BAG = REPO / 'sim_bridge' / 'bags' / 'reach_narrow_demos_mcap'
CONTRACT = REPO / 'config' / 'contracts' / 'reach_narrow.yaml'


def test_bundled_bag_imports_with_the_env_observations_and_succeeds(tmp_path):
    output = tmp_path / 'reach_narrow.safetensors'
    assert import_main([str(BAG), '--contract', str(CONTRACT), '-o', str(output),
                        '--quiet']) == 0
    data = DemonstrationSet.load(output)
    assert data.num_episodes == 25 and len(data.observation) == 2500
    assert data.observation.shape[1] == reach.OBS_DIM
    env = make_task('reach_narrow')
    for episode in (0, 7):
        rows = data.episode_index == episode
        # The recorder seeds the task once (--seed 0) and resets it once per episode.
        observation, _ = env.reset(seed=0)
        for _ in range(episode):
            observation, _ = env.reset()
        replayed = [observation]
        for action in data.action[rows]:
            observation, _, _, _, info = env.step(action)
            replayed.append(observation)
        imported = np.concatenate([data.observation[rows], data.next_observation[rows][-1:]])
        np.testing.assert_allclose(imported, np.array(replayed), atol=2e-5)
        assert info['success']  # within 2 cm at the last step
    size_kb = sum(f.stat().st_size for f in BAG.iterdir()) / 1024
    assert size_kb < 600, f'the bundled bag grew to {size_kb:.0f} KB'


def test_experiment_file_reads_the_bag_with_the_contract():
    sections = load_parameter_file(CONFIG_DIR / 'experiment_reach_narrow.yaml')
    assert sections['sim_bridge']['task'] == 'reach_narrow'
    assert sections['replay']['bags'] == ['sim_bridge/bags/reach_narrow_demos_mcap']
    assert sections['replay']['contract'] == sections['policy']['contract'] == 'reach_narrow'
