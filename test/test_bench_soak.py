"""
`csil-ros bench soak` for a few seconds: two robots, the runner's wall budget, every count.

The runner ends the run by its wall-clock budget (experiment.wall_budget_s): bridges first,
then the counts settle, so every transition a policy node published is in the replay store
(lost 0), and the report has RSS samples of every process and rates per robot.
"""

import json
from pathlib import Path
import subprocess
import sys

from csil_ros.bench.soak import growth, process_name, rate
from domains import domain_id

REPO = Path(__file__).resolve().parents[1]
NODES = ['learner', 'policy_0', 'policy_1', 'replay', 'runner', 'sim_bridge_0', 'sim_bridge_1']


def test_a_short_soak_loses_nothing_and_samples_every_process(tmp_path):
    # 60 s of wall budget: on a slow 2-core host the seven processes' start and the learner's
    # pretraining took all of an 18 s budget, and a robot sent nothing; 36 s is too tight with
    # a run beside the tests.
    result = subprocess.run(
        [sys.executable, '-m', 'csil_ros.bench.cli', 'soak', '--minutes', '1.0', '--robots', '2',
         '--sample-s', '2', '--pretrain-steps', '100', '--run-dir', str(tmp_path), '--json',
         '--domain-id', str(domain_id('bench_soak'))],
        cwd=REPO, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report['ended_by'] == 'wall_budget' and report['runner_exit'] == 0
    assert report['robots'] == 2 and report['minutes'] == 1.0
    assert report['lost'] == 0 and report['lost_transitions'] == {'0': 0, '1': 0}
    assert min(report['sent_per_robot'].values()) > 0
    assert report['transitions_stored'] == report['transitions_sent']
    assert report['duplicates'] == 0 and report['gaps'] == 0
    assert sorted(report['rss_growth_mb']) == NODES
    assert all(last > 10 for _, last in report['rss_mb_first_last'].values())
    assert min(report['steps_per_s'].values()) > 0
    summary = json.loads((tmp_path / 'run' / 'summary.json').read_text())
    assert all(status == {'code': 0, 'killed': False}
               for status in summary['exit_codes'].values()), summary['exit_codes']


def test_the_report_helpers():
    assert process_name(['python', '-u', '-m', 'csil_ros.nodes.policy_node', '--ros-args', '-r',
                         '__ns:=/robot_3']) == 'policy_3'
    assert process_name(['python', '-m', 'sim_bridge.node', '--ros-args']) == 'sim_bridge_0'
    assert process_name(['python', '-m', 'csil_ros.nodes.replay_node']) == 'replay'
    assert process_name(['bash']) == ''
    assert growth([1.0, 1.0, 2.0, 3.0, 4.0, 4.0]) == 3.0 and growth([5.0]) == 0.0
    # Counted from the first change to the last: idle time before and after is left out.
    assert rate([(0, 0), (10, 0), (11, 5), (12, 10), (20, 10)]) == 5.0
