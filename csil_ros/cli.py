"""
The pip-facing `csil-ros` command: one subcommand per program in csil_ros.programs.

In a ROS 2 workspace each program is its own executable (`ros2 run csil_ros reference_loop`);
installed with pip into a virtualenv, the same programs are `csil-ros reference ...`. Both are
built from the one table in csil_ros/programs.py (setup.py reads it for the console scripts, this
module for the subcommands), so a program added there is reachable both ways and the two lists
cannot drift. Programs are imported only when chosen, so `csil-ros --help` stays fast and one
program's heavy imports (torch, mujoco, rclpy) never slow down or break another.
"""

import argparse
import importlib
import os
import sys

from csil_ros.programs import PROGRAMS


def _subcommands():
    """Map each subcommand name to its (executable, 'module:function', help) from the table."""
    return {
        name: (executable, target, help_text)
        for executable, (name, target, help_text) in PROGRAMS.items()}


def build_parser():
    """Return the top-level parser; it only lists and validates subcommands."""
    parser = argparse.ArgumentParser(
        prog='csil-ros',
        description='CSIL online finetuning of behavioural-cloning policies '
                    '(the same programs as `ros2 run csil_ros <executable>`).',
        epilog='Run `csil-ros <command> --help` for the options of one command.')
    commands = parser.add_subparsers(
        dest='command', metavar='<command>', title='commands')
    for name, (executable, _, help_text) in sorted(_subcommands().items()):
        # add_help=False: `--help` after a subcommand belongs to that program, not to us.
        commands.add_parser(
            name, add_help=False, help=f'{help_text} [ros2 run csil_ros {executable}]')
    return parser


def load(target):
    """Import 'module:function' and return the function."""
    module_name, _, function_name = target.partition(':')
    return getattr(importlib.import_module(module_name), function_name)


def main(argv=None):
    """Run `csil-ros <command> [args...]`; return the program's exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # The ROS Python wheels put their ament resource index under the venv's prefix but leave
    # AMENT_PREFIX_PATH unset, and ament_index_python raises until it is set. A sourced ROS
    # workspace sets it already, and then it is left alone.
    os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

    subcommands = _subcommands()
    if argv and argv[0] in subcommands:
        # Dispatch by hand rather than through argparse, so every remaining argument (including
        # --help and options that look like ours) reaches the program untouched.
        _, target, _ = subcommands[argv[0]]
        rc = load(target)(argv[1:])
        return 0 if rc is None else rc

    parser = build_parser()
    # Only --help, no command, or an unknown command get here: argparse prints the help or
    # "invalid choice" and exits with 0 or 2.
    parser.parse_args(argv)
    parser.print_usage(sys.stderr)
    print('csil-ros: error: a command is required', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
