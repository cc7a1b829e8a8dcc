"""`csil-ros bench first-updates`: one start state, the first updates per actor warmup."""

import json

from csil_ros.bench.first_updates import main
from tiny_runs import TINY_PUSH_RUN as TINY


def test_first_updates_per_warmup_from_one_kept_start_state(tmp_path, capsys):
    args = ['--task', 'push', '--warmups', '0', '50', '--updates', '1', '4', '--results',
            str(tmp_path), '--json'] + TINY
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    cell = tmp_path / 'push_d10_s0'
    assert [r['warmup'] for r in report['warmups']] == [0, 50]
    for result in report['warmups']:
        assert [row['updates'] for row in result['rows']] == [1, 4]
        assert all(0.0 <= row['score'] <= 1.0 and len(row['returns']) == 2
                   for row in result['rows'])
        assert result['lowest_score'] == min(row['score'] for row in result['rows'])
    assert 0.0 <= report['bc_score'] <= 1.0 and report['eval_episodes'] == 2
    # Adam's first step is the whole rate per parameter; a 50-update ramp makes it 1/50.
    no_warmup, warmup = (r['rows'][0]['parameter_distance'] for r in report['warmups'])
    assert 0.9 / 50 < warmup / no_warmup < 1.1 / 50
    assert (cell / 'first_updates.png').stat().st_size > 10_000
    start = json.loads((cell / 'start' / 'metrics.json').read_text())
    assert start['updates'] == 0  # the start state stops before the first update
    assert start['env_steps'] == 199
    # Each warmup resumes collection from the start state once, however many counts it runs.
    assert json.loads((cell / 'warmup_0' / 'progress.json').read_text())[
        'resumed_at_steps'] == [199]

    bc_log = (cell / 'start' / 'pretrain.csv').stat().st_mtime_ns
    assert main(args) == 0  # the start state is reused, and the updates repeat exactly
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == report
    assert (cell / 'start' / 'pretrain.csv').stat().st_mtime_ns == bc_log
    assert main(args[:-len(TINY)] + TINY[:2]) == 2  # other overrides: another folder
    assert 'holds runs made with --set' in capsys.readouterr().err
    assert main(args + ['--set', 'learner.policy.kind=mlp']) == 2  # another kind's start too
    assert 'holds runs made with --set' in capsys.readouterr().err
