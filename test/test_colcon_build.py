"""
Build the package with colcon in a scratch workspace and start every program as `ros2 run` does.

The package is copied (tracked files plus untracked ones git does not ignore, i.e. what a clone
plus the work in progress would hold) into <tmp>/src/csil_ros, then `colcon list` and
`colcon build --base-paths src` run there. colcon runs with this interpreter (the venv's python),
because colcon runs setup.py with its own sys.executable: that python's setuptools builds the
package and becomes the shebang of the installed executables.

ros2cli is not installable here, so the test resolves executables the way ros2run does:
ament_index_python.get_package_prefix('csil_ros') with AMENT_PREFIX_PATH pointing at the install
prefix, then every executable file in <prefix>/lib/csil_ros. Those scripts are run with
PYTHONPATH = <prefix>/lib/python3.X/site-packages prepended, which is what sourcing
install/setup.bash does; without it they would not find the installed csil_ros at all, and with it
first they import the installed copy rather than the source tree.
"""

import os
from pathlib import Path
import runpy
import shutil
import subprocess
import sys

from ament_index_python.packages import get_package_prefix
import pytest

pytestmark = pytest.mark.colcon

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'csil_ros'
PROGRAMS = runpy.run_path(str(REPO / PACKAGE / 'programs.py'))['PROGRAMS']
EXECUTABLES = sorted(PROGRAMS) + ['csil-ros']
SITE_PACKAGES = f'lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages'
# Never copied, whatever git says: local environments and colcon's own output.
SKIP = {'.git', '.venv', 'build', 'install', 'log', 'runs', '__pycache__', '.pytest_cache'}
COLCON = [
    sys.executable, '-c', 'import sys; from colcon_core.command import main; sys.exit(main())']


def _package_files():
    """Return the repository's files as relative paths, without ignored build output."""
    try:
        listed = subprocess.run(
            ['git', 'ls-files', '-z', '--cached', '--others', '--exclude-standard'],
            cwd=REPO, capture_output=True, check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError):
        # Not a git checkout (an unpacked tarball): take the tree itself.
        return [
            path.relative_to(REPO) for path in REPO.rglob('*')
            if path.is_file() and not SKIP & set(path.relative_to(REPO).parts)
            and not any(part.endswith('.egg-info') for part in path.parts)]
    names = [Path(name) for name in listed.decode().split('\0') if name]
    # git still lists tracked files deleted in the work tree.
    return [name for name in names if (REPO / name).is_file() and not SKIP & set(name.parts)]


def _run(command, cwd, env, timeout=120):
    result = subprocess.run(
        command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, (
        f'{command} exited {result.returncode}\nstdout:\n{result.stdout[-6000:]}\n'
        f'stderr:\n{result.stderr[-6000:]}')
    return result


def _file_names(directory):
    """Return the names of the plain, non-hidden files in a directory (none if it is absent)."""
    if not directory.is_dir():
        return []
    return sorted(
        p.name for p in directory.iterdir() if p.is_file() and not p.name.startswith('.'))


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """Return (workspace, install prefix, output of colcon list) after a colcon build."""
    ws = tmp_path_factory.mktemp('colcon_ws')
    source = ws / 'src' / PACKAGE
    for name in _package_files():
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, source / name)
    env = dict(os.environ)
    # A private COLCON_HOME so a developer's ~/.colcon defaults or mixins change nothing here.
    env['COLCON_HOME'] = str(ws / 'colcon_home')
    listing = _run(COLCON + ['list', '--base-paths', 'src'], ws, env)
    _run(COLCON + ['build', '--base-paths', 'src'], ws, env, timeout=300)
    return ws, ws / 'install' / PACKAGE, listing.stdout


@pytest.fixture(scope='module')
def run_env(workspace):
    """Return the environment `source install/setup.bash` would give, for the installed scripts."""
    _, prefix, _ = workspace
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        p for p in (str(prefix), os.environ.get('AMENT_PREFIX_PATH')) if p)
    env['PYTHONPATH'] = os.pathsep.join(
        p for p in (str(prefix / SITE_PACKAGES), os.environ.get('PYTHONPATH')) if p)
    return env


def test_colcon_sees_an_ament_python_package(workspace):
    _, _, listing = workspace
    rows = [line.split('\t') for line in listing.splitlines() if line.strip()]
    assert [PACKAGE, 'src/' + PACKAGE, '(ros.ament_python)'] in rows, listing


def test_share_and_index_files_are_installed(workspace):
    ws, prefix, _ = workspace
    assert (prefix / 'share' / PACKAGE / 'package.xml').is_file()
    assert (prefix / 'share/ament_index/resource_index/packages' / PACKAGE).is_file()
    # Everything in config/ and its subfolders (contracts/) is installed, nothing else.
    source_config = ws / 'src' / PACKAGE / 'config'
    for folder in [source_config] + [p for p in source_config.rglob('*') if p.is_dir()]:
        installed = prefix / 'share' / PACKAGE / 'config' / folder.relative_to(source_config)
        assert _file_names(installed) == _file_names(folder), folder


def test_package_data_is_installed(workspace):
    ws, prefix, _ = workspace
    source = ws / 'src' / PACKAGE
    wanted = [
        *source.glob('sim_bridge/tasks/assets/**/*.xml'),
        *source.glob('sim_bridge/**/*.json'),
        *source.glob('sim_bridge/**/*.safetensors')]
    missing = [
        str(path.relative_to(source)) for path in wanted
        if not (prefix / SITE_PACKAGES / path.relative_to(source)).is_file()]
    assert not missing, f'not installed: {missing}'


def test_installed_copy_is_imported(workspace, run_env):
    _, prefix, _ = workspace
    result = _run(
        [sys.executable, '-c', 'import csil_ros, sim_bridge; '
         'print(csil_ros.__file__); print(sim_bridge.__file__)'], prefix, run_env)
    for line in result.stdout.split():
        assert Path(line).is_relative_to(prefix / SITE_PACKAGES), result.stdout


def test_executables_resolve_as_ros2_run_does(workspace, monkeypatch):
    _, prefix, _ = workspace
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    found_prefix = get_package_prefix(PACKAGE)
    assert Path(found_prefix) == prefix
    # ros2run.api.get_executable_paths: executable files under <prefix>/lib/<package>.
    lib = Path(found_prefix) / 'lib' / PACKAGE
    found = sorted(
        p.name for p in lib.rglob('*') if p.is_file() and os.access(p, os.X_OK))
    assert found == sorted(EXECUTABLES)


@pytest.mark.parametrize('executable', EXECUTABLES)
def test_executable_help(workspace, run_env, executable):
    _, prefix, _ = workspace
    path = prefix / 'lib' / PACKAGE / executable
    # No cwd in the source tree, so nothing can be imported from there by accident.
    result = _run([str(path), '--help'], prefix, run_env, timeout=120)
    assert result.stdout.strip(), f'{executable} --help printed nothing'
