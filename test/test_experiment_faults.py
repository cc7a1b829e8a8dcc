"""
The experiment runner under faults, over real processes and DDS (a tiny push experiment).

SIGINT to `csil-ros experiment` stops every node cleanly within seconds and leaves a readable
run folder that says it was interrupted; SIGKILL of the runner itself leaves no orphan (each
child was started with PR_SET_PDEATHSIG = SIGTERM); a node killed with SIGKILL mid-run is named
and the others are stopped; no argument ever passes through a shell. Each run has its own ROS
domain. (A run ended by its wall-clock budget is tested with the soak, test_bench_soak.py.)
"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from csil_ros.experiment.processes import NodeSpec, ProcessGroup
from domains import domain_id
from test_experiment import _params_file, TINY

REPO = Path(__file__).resolve().parents[1]
NODES = ('learner', 'policy_0', 'replay', 'sim_bridge_0')
SHELL = '$(touch {0}) `touch {0}` ;touch {0}'  # run as shell code, these create the file


def _start(params, run_dir, domain):
    return subprocess.Popen(
        [sys.executable, '-m', 'csil_ros.experiment.cli', '--config', str(params), '--run-dir',
         str(run_dir), '--domain-id', str(domain), '--no-progress'],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _children(pid):
    """Return {pid: command line} of the processes whose parent is `pid`."""
    out = subprocess.run(['ps', '-ewwo', 'pid=,ppid=,args='], capture_output=True,
                         text=True).stdout
    rows = [line.split(None, 2) for line in out.splitlines()]
    return {int(row[0]): row[2] for row in rows if len(row) == 3 and int(row[1]) == pid}


def _leftovers(run_dir):
    """Return the command lines of running processes that name `run_dir` (from /proc)."""
    found = []
    for entry in Path('/proc').iterdir():
        try:
            if entry.name.isdigit() and (entry / 'stat').read_text().split()[2] != 'Z':
                cmdline = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
                found += [cmdline] if str(run_dir) in cmdline else []
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue  # ended meanwhile
    return found


def _wait_all_up(runner, run_dir, timeout=60.0):
    """Wait until every node wrote its first log line; return {node name: pid}."""
    logs = run_dir / 'logs'
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert runner.poll() is None, runner.communicate()
        up = [logs / f'{name}.log' for name in NODES]
        if all(path.is_file() and path.stat().st_size for path in up):
            pids = {}
            for pid, args in _children(runner.pid).items():
                for name, module in (('learner', 'learner_node'), ('replay', 'replay_node'),
                                     ('policy_0', 'policy_node'), ('sim_bridge_0', 'sim_bridge')):
                    if module in args:
                        pids[name] = pid
            assert sorted(pids) == sorted(NODES), pids
            return pids
        time.sleep(0.2)
    raise AssertionError('the nodes did not start')


def _finish(runner, timeout=60.0):
    """Wait for the runner; return (exit code, seconds, stderr)."""
    start = time.monotonic()
    try:
        _, err = runner.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        runner.kill()
        _, err = runner.communicate()
        raise AssertionError(f'the runner did not exit within {timeout} s:\n{err}') from None
    return runner.returncode, time.monotonic() - start, err


def _gone(run_dir, timeout=20.0):
    deadline = time.monotonic() + timeout
    while _leftovers(run_dir) and time.monotonic() < deadline:
        time.sleep(0.2)
    return _leftovers(run_dir)


def test_sigint_stops_every_node_cleanly_and_says_interrupted(tmp_path):
    marker = tmp_path / 'shell-ran'
    run_dir = tmp_path / ('run ' + SHELL.format(marker))  # passed as one argument, literally
    runner = _start(_params_file(tmp_path, TINY), run_dir, domain_id('experiment_faults', 0))
    _wait_all_up(runner, run_dir)
    time.sleep(1.0)
    runner.send_signal(signal.SIGINT)
    code, seconds, err = _finish(runner)
    assert code == 130 and 'interrupted' in err, err
    assert seconds < 20.0, f'{seconds:.1f} s to stop'  # (shutdown_timeout_s is 30)
    summary = json.loads((run_dir / 'summary.json').read_text())
    assert summary['interrupted'] is True and summary['ended_by'] == 'interrupted'
    assert summary['complete'] is False
    assert summary['exit_codes'] == {name: {'code': 0, 'killed': False} for name in NODES}
    assert (run_dir / 'config.yaml').is_file() and (run_dir / 'metrics.json').is_file()
    assert _gone(run_dir) == []
    assert not marker.exists()


def test_a_node_killed_mid_run_is_named_and_the_others_stop(tmp_path):
    run_dir = tmp_path / 'run'
    runner = _start(_params_file(tmp_path, TINY), run_dir, domain_id('experiment_faults', 1))
    pids = _wait_all_up(runner, run_dir)
    time.sleep(1.0)
    os.kill(pids['replay'], signal.SIGKILL)
    code, seconds, err = _finish(runner)
    assert code == 1 and 'node replay was killed by SIGKILL' in err, err
    assert seconds < 25.0, f'{seconds:.1f} s to stop the others'
    summary = json.loads((run_dir / 'summary.json').read_text())
    assert summary['failed_node'] == 'replay' and summary['ended_by'] == 'error'
    others = {name: status for name, status in summary['exit_codes'].items()
              if name != 'replay'}
    assert others == {name: {'code': 0, 'killed': False} for name in NODES if name != 'replay'}
    assert _gone(run_dir) == []


def test_sigkill_of_the_runner_leaves_no_orphan(tmp_path):
    run_dir = tmp_path / 'run'
    runner = _start(_params_file(tmp_path, TINY), run_dir, domain_id('experiment_faults', 2))
    pids = _wait_all_up(runner, run_dir)
    runner.kill()
    runner.communicate()
    # The children (own sessions: no terminal signal reaches them) get SIGTERM from the kernel
    # when their parent dies, and shut down as they do on SIGINT.
    assert _gone(run_dir) == []
    for name, pid in pids.items():
        try:
            cmdline = Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode()
        except FileNotFoundError:
            continue
        assert str(run_dir) not in cmdline, (name, cmdline)  # (or the pid was reused)


def test_arguments_never_pass_through_a_shell(tmp_path):
    marker = tmp_path / 'shell-ran'
    value = SHELL.format(marker)
    env = {'ROS_DOMAIN_ID': str(domain_id('experiment_faults', 3)),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    group = ProcessGroup(tmp_path / 'logs', env)
    process = group.start(NodeSpec('policy', 'csil_ros.nodes.policy_node',
                                   ['-p', f'contract:={value}']))
    process.process.wait(timeout=60.0)  # a contract that does not exist: exit 1
    exits = group.stop(1.0)
    assert exits == {'policy': (1, False)}
    assert value in (tmp_path / 'logs' / 'policy.log').read_text()  # the literal value
    assert not marker.exists()
