"""Build and install csil_ros (ament_python): `colcon build` in a workspace, or pip in a venv."""

from glob import glob
import os
import runpy

from setuptools import find_packages
from setuptools import setup

package_name = 'csil_ros'
here = os.path.dirname(os.path.abspath(__file__))

# The table is read as a plain file: importing csil_ros here would need its dependencies (numpy,
# torch, ...) at build time, and colcon runs setup.py before anything is installed.
PROGRAMS = runpy.run_path(os.path.join(here, package_name, 'programs.py'))['PROGRAMS']

console_scripts = [
    f'{executable} = {target}' for executable, (_, target, _) in sorted(PROGRAMS.items())]
console_scripts.append('csil-ros = csil_ros.cli:main')


def config_data_files():
    """
    Return data_files installing config/ and the bundled bags into share/csil_ros.

    Every plain file is taken (relative paths), so new configs install without edits here;
    config/contracts/push.yaml lands in share/csil_ros/config/contracts/ and
    sim_bridge/bags/push_demos_mcap/ in share/csil_ros/sim_bridge/bags/ (csil_ros.nodes.paths
    finds both in a source checkout and in an install).
    """
    entries = {}
    for path in sorted(glob('config/**/*', recursive=True) +
                       glob('sim_bridge/bags/**/*', recursive=True)):
        if os.path.isfile(path) and not os.path.basename(path).startswith('.'):
            entries.setdefault(os.path.dirname(path), []).append(path)
    return [(os.path.join('share', package_name, folder), files)
            for folder, files in sorted(entries.items())]


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    # MJCF models and saved weights/metadata shipped with the simulated tasks; '**' also
    # matches files directly in sim_bridge/ (setuptools >= 62.3 globs recursively).
    package_data={
        'sim_bridge': [
            'tasks/assets/*.xml',
            'tasks/assets/**/*.xml',
            '**/*.json',
            '**/*.safetensors',
        ],
    },
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ] + config_data_files(),
    # As in ros2/examples: the real dependencies are rosdep keys in package.xml and exact pins
    # in requirements.txt; listing torch here could make pip fetch a CUDA build.
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='csil_ros maintainers',
    maintainer_email='maintainers@csil-ros.dev',
    description='Online finetuning of behavioural-cloning policies with CSIL on ROS 2.',
    license='Apache-2.0',
    # Not tests_require: setuptools >= 72 dropped it and warns 'Unknown distribution option' on
    # every build; newer `ros2 pkg create` templates write this extra instead.
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': console_scripts,
        # Derived observation features contracts may name (csil_ros/contract/derived.py).
        'csil_ros.derived_features': [
            'push.fingertip_xy = sim_bridge.tasks.push:forward_kinematics',
        ],
    },
)
