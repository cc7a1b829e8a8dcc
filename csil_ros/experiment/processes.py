"""
Child processes of an experiment, started as a launch file would start them.

ros2 launch is not installable from the wheels. Each node is `python -m <module> --ros-args
...`, its output in its own log file, on the experiment's ROS domain, with no shell between
(arguments are passed as a list, so no user string is ever interpreted by a shell).
"""

import ctypes
from dataclasses import dataclass, field
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

LOG_TAIL_LINES = 15  # lines of a dead node's log repeated in the runner's error
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with(parent: int):
    """Return a preexec_fn: SIGTERM the child when `parent` dies, even by SIGKILL (no orphans)."""
    def arm():
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):  # not Linux: the runner's own shutdown stops them
            return
        if os.getppid() != parent:  # the runner died between fork and prctl: nobody will tell
            os.kill(os.getpid(), signal.SIGTERM)
    return arm


@dataclass
class NodeSpec:
    """One node process to start."""

    name: str  # unique within the experiment, e.g. 'policy_0'; names the log file
    module: str  # Python module with a main(), e.g. 'csil_ros.nodes.policy_node'
    ros_args: list = field(default_factory=list)  # after --ros-args: params file, -p, -r


class NodeProcess:
    """A started node: its Popen, log file and exit bookkeeping."""

    def __init__(self, spec: NodeSpec, log_dir: Path, env: dict):
        """Start the process with stdout and stderr in log_dir/<name>.log."""
        self.spec = spec
        self.log_path = log_dir / f'{spec.name}.log'
        self._log = open(self.log_path, 'w')
        command = [sys.executable, '-u', '-m', spec.module, '--ros-args', *spec.ros_args]
        self.process = subprocess.Popen(
            command, env=env, stdout=self._log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_die_with(os.getpid()))

    def poll(self):
        """Return the exit code, or None while running."""
        return self.process.poll()

    def exit_text(self) -> str:
        """Say how the process ended: 'exited with code 1' or 'was killed by SIGKILL'."""
        code = self.process.poll()
        if code is not None and code < 0:
            try:
                return f'was killed by {signal.Signals(-code).name}'
            except ValueError:
                return f'was killed by signal {-code}'
        return f'exited with code {code}'

    def tail(self, lines: int = LOG_TAIL_LINES) -> str:
        """Return the last lines of the node's log."""
        self._log.flush()
        text = self.log_path.read_text(errors='replace').splitlines()
        return '\n'.join(text[-lines:])

    def interrupt(self):
        """Send SIGINT (the nodes' clean-shutdown signal) if still running."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)

    def wait(self, timeout: float):
        """Wait up to `timeout` s; kill the process group after it. Return (code, killed)."""
        try:
            return self.process.wait(timeout=max(timeout, 0.0)), False
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            return self.process.wait(timeout=10), True

    def close(self):
        """Close the log file."""
        self._log.close()


class ProcessGroup:
    """The experiment's processes: started in order, watched, stopped in reverse order."""

    def __init__(self, log_dir: Path, ros_env: dict):
        """Prepare the log folder and the environment every child gets."""
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, **ros_env, 'PYTHONUNBUFFERED': '1'}
        self.processes = []
        self.stopped = set()  # names stopped on purpose before the end (not failures)

    def start(self, spec: NodeSpec) -> NodeProcess:
        """Start one node."""
        process = NodeProcess(spec, self.log_dir, self.env)
        self.processes.append(process)
        return process

    def dead(self):
        """Return the processes that exited, except those stop_early stopped (failures)."""
        return [p for p in self.processes
                if p.poll() is not None and p.spec.name not in self.stopped]

    def stop_early(self, names, timeout: float) -> dict:
        """SIGINT the named processes and wait (kill after `timeout`); the rest keep running."""
        chosen = [p for p in self.processes if p.spec.name in names]
        self.stopped.update(p.spec.name for p in chosen)
        for process in chosen:
            process.interrupt()
        deadline = time.monotonic() + timeout
        return {p.spec.name: p.wait(deadline - time.monotonic()) for p in chosen}

    def stop(self, timeout: float = 20.0) -> dict:
        """
        SIGINT every process, newest first, and wait; kill what outlives `timeout`.

        Return {name: (exit code, killed)}. All are signalled before any wait, so nodes shut
        down in parallel and the total stays within about `timeout`.
        """
        for process in reversed(self.processes):
            process.interrupt()
        deadline = time.monotonic() + timeout
        result = {}
        for process in reversed(self.processes):
            result[process.spec.name] = process.wait(deadline - time.monotonic())
            process.close()
        return result
