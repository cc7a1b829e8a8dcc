"""The `--set` overrides that cut a push learning run of the bench programs to seconds."""

# Budgets of a few hundred steps, 32-wide networks and 64-row batches: the bench tests check
# plumbing (folders, resumes, reports), not learning, and the default widths made these runs
# three to four times slower.
TINY_PUSH_RUN = [
    '--set', 'learner.bc.steps=100', '--set', 'learner.critic_pretrain.steps=100',
    '--set', 'learner.min_online_transitions=200', '--set', 'policy.eval_episodes=2',
    '--set', 'learner.bc.batch_size=64', '--set', 'learner.critic_pretrain.batch_size=64',
    '--set', 'learner.replay.online_batch_size=64', '--set', 'learner.replay.demo_batch_size=64',
    '--set', 'learner.policy.hidden_sizes=[32, 32]', '--set', 'learner.policy.num_features=32',
    '--set', 'learner.critic.hidden_size=32']
