"""The pip-facing `csil-ros` command: its subcommands come from csil_ros.programs.PROGRAMS."""

import importlib.metadata
import os
from pathlib import Path
import subprocess
import sys

from csil_ros import cli
from csil_ros.bench import cli as bench_cli
from csil_ros.programs import PROGRAMS
import pytest

REPO = Path(__file__).resolve().parents[1]
SUBCOMMANDS = [name for name, _, _ in PROGRAMS.values()]


def test_program_table_is_well_formed():
    assert PROGRAMS, 'the program table is empty'
    assert len(set(SUBCOMMANDS)) == len(SUBCOMMANDS), f'duplicate subcommands: {SUBCOMMANDS}'
    for executable, (name, target, help_text) in PROGRAMS.items():
        module, sep, function = target.partition(':')
        assert sep and module and function.isidentifier(), (executable, target)
        assert name and not name.startswith('-') and help_text.strip(), (executable, name)


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(['--help'])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for executable, (name, _, help_text) in PROGRAMS.items():
        assert name in out
        assert executable in out
        # argparse wraps long help lines; compare words, not the line.
        assert help_text.split()[0] in out


def test_help_as_a_process_lists_every_subcommand():
    result = subprocess.run(
        [sys.executable, '-m', 'csil_ros.cli', '--help'], cwd=REPO, capture_output=True,
        text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    for name in SUBCOMMANDS:
        assert name in result.stdout


def test_unknown_subcommand_fails_clearly(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(['no-such-command'])
    assert exit_info.value.code != 0
    err = capsys.readouterr().err
    assert "invalid choice: 'no-such-command'" in err
    for name in SUBCOMMANDS:
        assert name in err


def test_no_subcommand_fails(capsys):
    assert cli.main([]) != 0
    assert 'a command is required' in capsys.readouterr().err


@pytest.fixture
def fake_program(tmp_path, monkeypatch):
    """Replace the table by one program whose main records its argv and returns a code."""
    (tmp_path / 'csil_fake_program.py').write_text(
        'calls = []\n'
        '\n'
        '\n'
        'def main(argv=None):\n'
        '    calls.append(argv)\n'
        '    return int(argv[-1]) if argv and argv[-1].isdigit() else None\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli, 'PROGRAMS', {
        'fake_program': ('fake', 'csil_fake_program:main', 'a fake program')})
    yield
    sys.modules.pop('csil_fake_program', None)


def test_subcommand_gets_the_rest_of_argv_and_its_exit_code(fake_program):
    assert cli.main(['fake', '--help', '-x', 'y', '3']) == 3
    assert cli.main(['fake']) == 0  # None from main means success
    calls = sys.modules['csil_fake_program'].calls
    assert calls == [['--help', '-x', 'y', '3'], []]


def test_ament_prefix_path_defaults_to_the_venv(fake_program, monkeypatch):
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    cli.main(['fake'])
    assert os.environ['AMENT_PREFIX_PATH'] == sys.prefix
    monkeypatch.setenv('AMENT_PREFIX_PATH', '/opt/ros/jazzy')
    cli.main(['fake'])
    assert os.environ['AMENT_PREFIX_PATH'] == '/opt/ros/jazzy'


def test_installed_console_script_lists_every_subcommand():
    try:
        distribution = importlib.metadata.distribution('csil_ros')
    except importlib.metadata.PackageNotFoundError:
        pytest.skip('csil_ros is not installed in this interpreter (bash .ci/setup installs it)')
    scripts = {ep.name for ep in distribution.entry_points if ep.group == 'console_scripts'}
    assert scripts == set(PROGRAMS) | {'csil-ros'}
    script = Path(sys.executable).parent / 'csil-ros'
    assert script.is_file() and os.access(script, os.X_OK), f'{script} missing'
    result = subprocess.run(
        [str(script), '--help'], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    for name in SUBCOMMANDS:
        assert name in result.stdout


@pytest.mark.parametrize('benchmark', ['sample-efficiency', 'expert'])
def test_bench_help_is_the_benchmarks_own(benchmark, capsys):
    with pytest.raises(SystemExit) as exit_info:
        bench_cli.main([benchmark, '--help'])
    assert exit_info.value.code == 0
    usage = capsys.readouterr().out.splitlines()[0]
    assert usage.startswith(f'usage: csil-ros bench {benchmark}'), usage
