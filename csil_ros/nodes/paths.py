"""
Where the package's configuration files are, in a source checkout and in a colcon install.

A parameter such as ``contract: push`` names a file of config/contracts; a value that is an
existing path (or ends in .yaml) is used as given. The pip wheels of ROS leave
AMENT_PREFIX_PATH unset, so the ament index is asked only when it is set.
"""

import os
from pathlib import Path

SOURCE_ROOT = Path(__file__).resolve().parents[2]
SOURCE_CONFIG = SOURCE_ROOT / 'config'


def package_roots() -> list:
    """Return the source checkout's root (when there is one), then the installed share/ folder."""
    roots = [SOURCE_ROOT] if SOURCE_CONFIG.is_dir() else []
    if os.environ.get('AMENT_PREFIX_PATH'):
        from ament_index_python.packages import get_package_share_directory, PackageNotFoundError
        try:
            roots.append(Path(get_package_share_directory('csil_ros')))
        except PackageNotFoundError:
            pass
    return roots


def config_dirs() -> list:
    """Return the config folders to search: the source tree's, then installed share/ ones."""
    return [root / 'config' for root in package_roots()]


def data_path(path: str) -> Path:
    """
    Resolve a data path such as 'sim_bridge/bags/push_demos_mcap'.

    As given (absolute, or relative to the working directory) when it exists; otherwise
    relative to the package's source root or its installed share/ folder, so parameter files
    can name bundled data wherever the program runs.
    """
    given = Path(path).expanduser()
    if given.exists() or given.is_absolute():
        return given
    for root in package_roots():
        if (root / given).exists():
            return root / given
    return given


def config_file(name_or_path: str, folder: str = '') -> Path:
    """Resolve a config file name ('push', 'push.yaml') in config/<folder>, or a path."""
    given = Path(name_or_path).expanduser()
    if given.is_file():
        return given
    if given.suffix not in ('', '.yaml') or len(given.parts) > 1:
        raise FileNotFoundError(f'no file at {given}')
    filename = given.name if given.suffix else f'{given.name}.yaml'
    searched = [d / folder / filename for d in config_dirs()]
    for path in searched:
        if path.is_file():
            return path
    raise FileNotFoundError(
        f'{name_or_path!r} is neither a file nor a name in '
        f'{", ".join(str(p.parent) for p in searched) or "config/ (not found)"}')
