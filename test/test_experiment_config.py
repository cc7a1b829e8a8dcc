"""
The experiment parameter files of config/ are generated from the nodes' parameter tables.

So every parameter is documented with its unit, range and default, and a table change that was
not regenerated into the files fails here (regenerate: python -m csil_ros.experiment.config_files).
"""

from csil_ros.experiment import cli as experiment_cli
from csil_ros.experiment.cli import experiment_file
from csil_ros.experiment.config_files import (CONFIG_DIR, EXPERIMENTS, flat_names,
                                              parameter_tables, render)
from csil_ros.experiment.runner import load_parameter_file
import pytest


@pytest.mark.parametrize('name', sorted(EXPERIMENTS))
def test_committed_file_matches_the_tables(name):
    """config/experiment_<name>.yaml is exactly what the tables render."""
    path = CONFIG_DIR / f'experiment_{name}.yaml'
    assert path.read_text() == render(name), (
        f'{path} is stale: run python -m csil_ros.experiment.config_files')


@pytest.mark.parametrize('name', sorted(EXPERIMENTS))
def test_every_parameter_is_known_and_documented(name):
    """Each section lists exactly its node's parameters, each with a comment line above."""
    path = CONFIG_DIR / f'experiment_{name}.yaml'
    sections = load_parameter_file(path)
    tables = parameter_tables()

    for section, values in sections.items():
        assert sorted(flat_names(values)) == sorted(tables[section]), section
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        stripped = line.strip()
        if stripped and not stripped.startswith('#') and not stripped.endswith(':'):
            assert lines[i - 1].strip().startswith('#'), f'undocumented: {line}'


def test_an_unknown_parameter_is_named():
    """Rendering an override that no table has fails with the parameter's name."""
    from csil_ros.experiment.config_files import render_section
    with pytest.raises(ValueError, match='no_such_parameter'):
        render_section(parameter_tables()['policy'], {'no_such_parameter': 1})


def test_experiments_on_one_task_get_their_own_run_folders():
    """The default run folder is named by the parameter file, so one run does not clear another."""
    from csil_ros.experiment.runner import default_run_dir
    folders = {name: default_run_dir(load_parameter_file(CONFIG_DIR / f'experiment_{name}.yaml'),
                                     CONFIG_DIR / f'experiment_{name}.yaml')
               for name in ('reach_narrow', 'reach_narrow_d5', 'push')}
    assert str(folders['push']) == 'runs/experiment/push-csil-s0'
    assert folders['reach_narrow'] != folders['reach_narrow_d5']


@pytest.mark.parametrize('given, found', [
    ('push', 'experiment_push.yaml'), ('reach_narrow_d5', 'experiment_reach_narrow_d5.yaml'),
    ('experiment_reach_mid', 'experiment_reach_mid.yaml'),
    ('experiment_hopper.yaml', 'experiment_hopper.yaml')])
def test_experiment_names_resolve_to_their_parameter_files(given, found):
    assert experiment_file(given) == CONFIG_DIR / found


def test_an_unknown_experiment_name_is_a_clear_error(capsys):
    assert experiment_cli.main(['--config', 'no_such_experiment']) == 2
    assert "'no_such_experiment' is neither a file nor a name in" in capsys.readouterr().err
