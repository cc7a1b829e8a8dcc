"""
csil_ros/core, csil_ros/store and sim_bridge/tasks run without ROS: no ROS import at all.

The algorithm and the simulated tasks are used by the single-process reference loop, by the
benchmarks and by tests on machines that have no ROS at all; only the node layer may talk ROS.
The check reads the sources with ast (so strings and comments that mention rclpy do not count and
imports inside functions or try blocks do), then imports every module in a fresh interpreter and
looks at sys.modules, which also catches a ROS import pulled in through a third-party package.
"""

import ast
import json
from pathlib import Path
import subprocess
import sys
import textwrap

import pytest

REPO = Path(__file__).resolve().parents[1]
ROS_FREE_DIRS = ('csil_ros/core', 'csil_ros/store', 'sim_bridge/tasks')


def banned(module):
    """Return True if `module` (a dotted name) is a ROS package or part of one."""
    top = module.split('.')[0]
    return (
        top in ('rclpy', 'rcl', 'rosbags', 'builtin_interfaces', 'message_filters')
        or top.startswith(('rcl_', 'rmw', 'rosidl', 'ament', 'rosbag2', 'tf2'))
        or top.endswith(('_msgs', '_srvs', '_interfaces')))


def _call_name(node):
    """Return 'importlib.import_module' / '__import__' style names of a call, else ''."""
    func = node.func
    if isinstance(func, ast.Name):
        return func.id
    if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
        return f'{func.value.id}.{func.attr}'
    return ''


def ros_imports(source, filename='<string>'):
    """Yield (line, module) for every ROS import in Python source text."""
    for node in ast.walk(ast.parse(source, filename=filename)):
        if isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            # Relative imports stay inside the package.
            modules = [node.module] if node.level == 0 and node.module else []
        elif (isinstance(node, ast.Call)
              and _call_name(node) in ('__import__', 'importlib.import_module', 'import_module')
              and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            modules = [node.args[0].value]
        else:
            continue
        for module in modules:
            if banned(module):
                yield node.lineno, module


def _sources():
    """Return the .py files under the ROS-free directories, relative to the repository."""
    files = []
    for directory in ROS_FREE_DIRS:
        files.extend(sorted((REPO / directory).rglob('*.py')))
    return [path.relative_to(REPO) for path in files]


def _module_name(relative_path):
    parts = list(relative_path.with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


@pytest.mark.parametrize('source, expected', [
    ('import rclpy', [(1, 'rclpy')]),
    ('from std_msgs.msg import String', [(1, 'std_msgs.msg')]),
    ('import os\ndef f():\n    from std_srvs.srv import Trigger', [(3, 'std_srvs.srv')]),
    ('try:\n    import rosidl_runtime_py\nexcept ImportError:\n    pass',
     [(2, 'rosidl_runtime_py')]),
    ('import numpy, builtin_interfaces.msg', [(1, 'builtin_interfaces.msg')]),
    ('from ament_index_python import get_package_share_directory',
     [(1, 'ament_index_python')]),
    ('from rosbags.highlevel import AnyReader', [(1, 'rosbags.highlevel')]),
    ('import importlib\nimportlib.import_module("rclpy.node")', [(2, 'rclpy.node')]),
    ('import numpy\nimport torch\nfrom . import msgs\n# import rclpy\nx = "import rclpy"', []),
])
def test_checker_finds_ros_imports(source, expected):
    assert list(ros_imports(source)) == expected


def test_sources_import_no_ros():
    sources = _sources()
    # An empty walk would pass vacuously: csil_ros/core always has modules.
    assert any(path.parts[:2] == ('csil_ros', 'core') for path in sources), sources
    found = []
    for path in sources:
        text = (REPO / path).read_text(encoding='utf-8')
        found.extend(f'{path}:{line}: imports {module}'
                     for line, module in ros_imports(text, str(path)))
    assert not found, 'ROS imports where none are allowed:\n' + '\n'.join(found)


def test_importing_modules_loads_no_ros():
    modules = [_module_name(path) for path in _sources()]
    probe = textwrap.dedent("""
        import importlib, json, sys
        before = set(sys.modules)
        for name in sys.argv[1:]:
            importlib.import_module(name)
        print(json.dumps(sorted(set(sys.modules) - before)))
    """)
    # A fresh interpreter: this test process may have rclpy loaded by other tests. Run from the
    # source tree so the check is about these files, not an installed copy.
    result = subprocess.run(
        [sys.executable, '-c', probe, *modules], cwd=REPO, capture_output=True, text=True,
        timeout=300)
    assert result.returncode == 0, f'importing {modules} failed:\n{result.stderr}'
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    ros = [name for name in loaded if banned(name)]
    assert not ros, f'importing {modules} loaded ROS modules: {ros}'
