# Single-process reference loop on the 'push' task (csil-ros reference --config ...).
# Every key of the loop and of the learner is listed with its unit; omitted keys take the
# defaults of csil_ros/core/config.py (the authors' constants).
task: push
method: csil            # csil | csil_mlp | csil_no_refine | sqil | bc | sac
seed: 0
demo_episodes: 10       # scripted-expert demonstrations
env_steps: 20000        # online environment steps, including the warm-up below
eval_every: 2000        # environment steps between deterministic evaluations
eval_episodes: 20       # episodes per evaluation
checkpoint_every: 5000  # environment steps between resumable checkpoints
learner:
  bc:
    steps: 10000        # Adam steps of faithful BC (reference: 25000; 10 demos fit in fewer)
  critic_pretrain:
    # SARSA steps (reference: 5000). After 3000 the critic was far below its fixed point and
    # the online phase unlearned BC within 6k updates; 20000 held BC's level for 8k updates in
    # two runs, but the full 20k-step run still collapsed later (README, "Push, the main job
    # until 2026-12-24"): this experiment does not yet show CSIL improving BC.
    steps: 20000
  replay:
    min_online_transitions: 2000  # BC-collected transitions before updates start (ref. 10000)
