"""sim_bridge.tasks must stay importable without ROS: no rclpy or *_msgs imports."""

import ast
import pathlib

TASKS_DIR = pathlib.Path(__file__).resolve().parents[1] / 'sim_bridge' / 'tasks'


def _imported_modules(path):
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module


def test_no_ros_imports_in_tasks():
    files = sorted(TASKS_DIR.rglob('*.py'))
    assert files, f'no sources found under {TASKS_DIR}'
    offending = [
        f'{path.name}: {module}' for path in files for module in _imported_modules(path)
        if module.split('.')[0] == 'rclpy' or module.split('.')[0].endswith('_msgs')]
    assert not offending, f'ROS imports in sim_bridge/tasks: {offending}'
