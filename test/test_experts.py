"""The shipped SAC experts (sim_bridge/experts) load, fit their task and reach their records."""

import json

from csil_ros.reference.rollouts import evaluate
import numpy as np
import pytest
from sim_bridge.expert_training import EVAL_SEED
from sim_bridge.tasks import EXPERT_DIR, GYM_IDS, make_expert, make_task

RECORDS = sorted(EXPERT_DIR.glob('*.json'))


def test_every_record_names_a_locomotion_task_and_has_its_weights():
    for record in RECORDS:
        summary = json.loads(record.read_text())
        assert summary['task'] == record.stem and summary['task'] in GYM_IDS
        assert (EXPERT_DIR / f'{record.stem}.safetensors').is_file()
        assert summary['eval_episodes'] >= 20
        assert len(summary['expert_returns']) == summary['eval_episodes']
        assert summary['expert_return_mean'] > summary['random_return_mean']


@pytest.mark.parametrize('record', RECORDS, ids=[r.stem for r in RECORDS])
def test_expert_reaches_its_recorded_returns(record):
    """The first recorded evaluation episodes, replayed: same seeds, deterministic actions."""
    summary = json.loads(record.read_text())
    env = make_task(summary['task'])
    expert = make_expert(summary['task'], env)
    assert expert.info.action_dim == env.action_space.shape[0]
    episodes = 3
    result = evaluate(env, expert.act, episodes, EVAL_SEED)
    recorded = np.array(summary['expert_returns'][:episodes])
    # Another CPU's float rounding can change a contact-rich rollout a little, not its level.
    assert result['return_mean'] >= 0.9 * recorded.mean(), (result['returns'], recorded)
    spread = summary['expert_return_mean'] - summary['random_return_mean']
    assert abs(result['return_mean'] - recorded.mean()) <= 0.1 * spread
