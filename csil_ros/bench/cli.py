"""
Dispatch `csil-ros bench <name>` (and `ros2 run csil_ros bench <name>`) to a benchmark.

Each benchmark prints a readable report and, with --json, one JSON object as its last line.
"""

import argparse
import importlib
import sys

# benchmark name -> (module with main(argv), help)
BENCHMARKS = {
    'learner': ('csil_ros.bench.learner',
                'CSIL and SAC update steps per second and the fraction of the matmul roofline'),
    'import': ('csil_ros.bench.import_bench',
               'rosbag import messages/s against a plain rosbags read-and-deserialize loop'),
    'expert': ('csil_ros.bench.expert',
               'task expert vs random policy (success, return); bridge lockstep steps/s vs raw'),
    'latency': ('csil_ros.bench.latency',
                'policy node observation-to-command latency at 100 and 500 Hz under weight swaps'),
    'soak': ('csil_ros.bench.soak',
             'the node suite for N minutes with K robots: RSS growth per process, transitions '
             'sent vs stored, steps/s per robot, learner updates/s'),
    'pipeline': ('csil_ros.bench.pipeline',
                 'online env steps/s of the ROS experiment (lockstep) vs the reference loop'),
    'sample-efficiency': ('csil_ros.bench.sample_efficiency',
                          'methods x tasks x demos x seeds through the node suite, resumable'),
    'first-updates': ('csil_ros.bench.first_updates',
                      'what the first online updates do to a BC policy, per actor warmup'),
    'paired-eval': ('csil_ros.bench.paired_evaluation',
                    'pi_BC against the finetuned actor on the same episodes, by demo distance'),
    'reward-alignment': ('csil_ros.bench.reward_alignment',
                         'does the coherent reward order episodes as the task score does'),
    'figure2': ('csil_ros.bench.figure2',
                'seed Figure 2: samples of each policy class after BC on 1-D toy data, PNG'),
}


def main(argv=None) -> int:
    """Run one benchmark by name."""
    parser = argparse.ArgumentParser(prog='csil-ros bench', description=__doc__.strip())
    parser.add_argument('name', choices=sorted(BENCHMARKS),
                        help='; '.join(f'{k}: {v[1]}' for k, v in BENCHMARKS.items()))
    # REMAINDER: everything after the name, --help included, is the benchmark's own argument.
    parser.add_argument('arguments', nargs=argparse.REMAINDER,
                        help='options of the benchmark (`csil-ros bench NAME --help`)')
    args = parser.parse_args(argv)
    module = importlib.import_module(BENCHMARKS[args.name][0])
    return module.main(args.arguments)


if __name__ == '__main__':
    sys.exit(main())
