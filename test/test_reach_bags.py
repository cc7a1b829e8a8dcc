"""
The bundled bags of the reach tasks, their contracts and their experiment files.

Each bag imports through its contract (config/contracts/<task>.yaml) into the env's own
observations (replaying the imported actions from the recorder's reset gives them again), and
each experiment file runs the task from that bag with the same contract on both sides.
"""

from csil_ros.core.data import DemonstrationSet
from csil_ros.experiment.config_files import CONFIG_DIR
from csil_ros.experiment.runner import load_parameter_file
from csil_ros.importer.cli import main as import_main
from import_fixtures import REPO
import numpy as np
import pytest
from sim_bridge.tasks import make_task, reach

TASKS = ('reach', 'reach_narrow', 'reach_mid')
# experiment file -> the task it runs
EXPERIMENT_TASKS = {'reach_narrow': 'reach_narrow', 'reach_narrow_d5': 'reach_narrow',
                    'reach_mid': 'reach_mid', 'reach': 'reach'}


@pytest.mark.parametrize('task', TASKS)
def test_bundled_bag_imports_with_the_env_observations_and_succeeds(task, tmp_path):
    bag = REPO / 'sim_bridge' / 'bags' / f'{task}_demos_mcap'
    contract = REPO / 'config' / 'contracts' / f'{task}.yaml'
    output = tmp_path / f'{task}.safetensors'
    assert import_main([str(bag), '--contract', str(contract), '-o', str(output),
                        '--quiet']) == 0
    data = DemonstrationSet.load(output)
    assert data.num_episodes == 25 and len(data.observation) == 2500
    assert data.observation.shape[1] == reach.OBS_DIM
    env = make_task(task)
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
        assert info['success']  # within the task's tolerance at the last step
    size_kb = sum(f.stat().st_size for f in bag.iterdir()) / 1024
    assert size_kb < 600, f'the bundled bag grew to {size_kb:.0f} KB'


@pytest.mark.parametrize('experiment', sorted(EXPERIMENT_TASKS))
def test_experiment_file_reads_the_bag_with_the_contract(experiment):
    task = EXPERIMENT_TASKS[experiment]
    sections = load_parameter_file(CONFIG_DIR / f'experiment_{experiment}.yaml')
    assert sections['sim_bridge']['task'] == task
    assert sections['replay']['bags'] == [f'sim_bridge/bags/{task}_demos_mcap']
    assert sections['replay']['contract'] == sections['policy']['contract'] == task
