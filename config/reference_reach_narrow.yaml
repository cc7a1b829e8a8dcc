# Single-process reference loop on 'reach_narrow' (csil-ros reference --config ...): push's arm
# without the puck, targets in a 7 cm x 40 deg patch, success within 2 cm at the last step
# (sim_bridge/tasks/reach.py). The learner's settings are the push experiment's.
task: reach_narrow
method: csil            # csil | csil_mlp | csil_no_refine | sqil | bc | sac
seed: 0
demo_episodes: 10       # scripted-expert demonstrations
env_steps: 12000        # online environment steps, including the warm-up below
eval_every: 2000        # environment steps between deterministic evaluations
eval_episodes: 50       # episodes per evaluation (+-0.14 at 95 % near 0.5)
checkpoint_every: 5000  # environment steps between resumable checkpoints
learner:
  bc:
    steps: 10000        # Adam steps of faithful BC (reference: 25000; 10 demos fit in fewer)
  critic_pretrain:
    steps: 20000        # SARSA steps (reference: 5000), push's setting
  replay:
    min_online_transitions: 2000  # BC-collected transitions before updates start (ref. 10000)
