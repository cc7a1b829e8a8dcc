"""`csil-ros bench expert`: its report, the bridge driven over DDS, and tasks without an expert."""

import json

from bridge_fixtures import DOMAIN_ID
from csil_ros.bench.cli import main
from sim_bridge import tasks


def test_push_report_has_expert_random_and_bridge_rates(capsys):
    assert main(['expert', '--task', 'push', '--episodes', '3', '--raw-steps', '300',
                 '--bridge-steps', '100',
                 '--domain-id', str(DOMAIN_ID), '--json']) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report['task'] == 'push' and report['episodes'] == 3
    assert report['expert'] == 'PushExpert'
    assert report['expert_success'] == 1.0  # the scripted expert is near perfect
    assert report['expert_return'] > report['random_return']
    # Rates, not speed limits (a loaded machine is slower): DDS round trips cost ~25x a step.
    assert 0 < report['bridge_lockstep_steps_per_s'] < report['raw_steps_per_s']


def test_task_without_expert_evaluates_random_only(tmp_path, capsys, monkeypatch):
    # Every locomotion task ships an expert now: hide them, as in a checkout without weights.
    monkeypatch.setattr(tasks, 'EXPERT_DIR', tmp_path / 'no_experts')
    assert main(['expert', '--task', 'ant', '--episodes', '2', '--raw-steps', '100',
                 '--bridge-steps', '0', '--json']) == 0
    out = capsys.readouterr().out.strip().splitlines()
    report = json.loads(out[-1])
    assert report['expert'] is None and report['expert_return'] is None
    assert 'no expert for task' in out[0] and 'expert_success' not in report
    assert isinstance(report['random_return'], float)
    assert report['bridge_lockstep_steps_per_s'] is None


def test_a_style_the_task_expert_lacks_is_an_error(capsys):
    # A trained locomotion expert has no 'markov' style: an error, not a random-only report.
    assert main(['expert', '--task', 'hopper', '--expert-style', 'markov', '--episodes', '1',
                 '--raw-steps', '10', '--bridge-steps', '0', '--json']) == 1
    captured = capsys.readouterr()
    assert captured.out == ''
    assert "expert style 'markov' is push's" in captured.err
