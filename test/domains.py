"""
ROS domain ids of the test modules that start nodes: disjoint within a test run.

Each module takes its ids here instead of choosing a range of its own, so no two modules of one
run ever share a domain (before, two modules computed the same id from the same pid) and a
suite run beside another one on this machine (a developer's and CI's) meets it only when their
pids fall on the same run offset.
"""

import os

# ids per module, in this order; test_experiment_faults starts four runners, one domain each.
MODULE_WIDTHS = {
    'bridge': 1, 'chunks': 1, 'experiment': 1, 'experiment_faults': 4, 'bench_soak': 1,
    'learner': 1, 'node_startup': 1, 'node_suite_policy_kinds': 1, 'policy_node': 1,
    'policy_safety': 1, 'policy_waits': 1, 'replay_crash_recovery': 1, 'replay_node': 1,
    'sample_efficiency': 1, 'security': 1,
}
# Fast DDS derives ports from the domain id; ids above 232 overflow the port range.
MAX_DOMAIN_ID = 232
RUN_STRIDE = sum(MODULE_WIDTHS.values())
RUN_OFFSETS = (MAX_DOMAIN_ID + 1) // RUN_STRIDE


def domain_id(module, index=0):
    """Return ``module``'s ``index``-th domain id for this test run (this process's pid)."""
    if not 0 <= index < MODULE_WIDTHS[module]:
        raise IndexError(f'{module} has {MODULE_WIDTHS[module]} domain ids, not {index + 1}')
    first = 0
    for name, width in MODULE_WIDTHS.items():
        if name == module:
            break
        first += width
    return os.getpid() % RUN_OFFSETS * RUN_STRIDE + first + index
