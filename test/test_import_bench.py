"""`csil-ros bench import` runs end to end on a small bag and ends with its JSON line."""

import json

from csil_ros.bench import cli


def test_import_benchmark_reports_both_rates_as_json(capsys):
    assert cli.main(['import', '--seconds', '10', '--joint-hz', '200', '--repeats', '1',
                     '--json']) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    report = json.loads(lines[-1])
    # Per 5 s episode: 996 joint states, 99 commands, 99 puck poses, 10 goals, 2 events.
    assert report['messages'] == 2 * (996 + 99 + 99 + 10 + 2)
    assert report['episodes'] == 2 and report['transitions'] == 2 * 99
    assert report['import_msgs_per_s'] > 0 and report['rosbags_msgs_per_s'] > 0
    assert abs(report['ratio'] - report['import_msgs_per_s'] / report['rosbags_msgs_per_s']) < 1e-9
    assert any(line.startswith('ratio: ') for line in lines)
