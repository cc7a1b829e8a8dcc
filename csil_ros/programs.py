"""
The one table of programs: `ros2 run csil_ros <executable>` and `csil-ros <subcommand>`.

setup.py reads this file with runpy (it imports nothing), so the console scripts that colcon
installs into lib/csil_ros and the subcommands of the pip-facing `csil-ros` command cannot drift.
Only programs that really run are listed.
"""

# executable name -> (csil-ros subcommand, 'module:function', one-line help)
PROGRAMS = {
    'reference_loop': (
        'reference', 'csil_ros.reference.loop:main',
        'single-process CSIL/BC/SQIL training on a MuJoCo task, no ROS transport'),
    'import_demos': (
        'import-demos', 'csil_ros.importer.cli:main',
        'import demonstrations from rosbags through an interface contract (.safetensors)'),
    'train_expert': (
        'train-expert', 'sim_bridge.expert_training:main',
        'train a SAC expert for a locomotion task (resumable), weights + returns to JSON'),
    'sim_bridge': (
        'sim-bridge', 'sim_bridge.node:main',
        'MuJoCo robot stand-in: a task behind ROS 2 topics, realtime or lockstep'),
    'record_demos': (
        'record-demos', 'sim_bridge.recorder:main',
        'roll out a task expert into a demonstration rosbag (mcap or sqlite3)'),
    'policy': (
        'policy', 'csil_ros.nodes.policy_node:main',
        'policy inference node: observations -> commands, hot-swapped weights, transitions'),
    'replay': (
        'replay', 'csil_ros.nodes.replay_node:main',
        'replay node: demonstrations, durable append-only store, streams to learners'),
    'learner': (
        'learner', 'csil_ros.nodes.learner_node:main',
        'asynchronous CSIL learner node: BC, critic pretraining, online updates, weights'),
    'experiment': (
        'experiment', 'csil_ros.experiment.cli:main',
        'one-command experiment: every node as its own process, evaluation, run folder'),
    'bench': (
        'bench', 'csil_ros.bench.cli:main',
        'benchmarks (learner, expert, ...), JSON as the last line with --json'),
}
