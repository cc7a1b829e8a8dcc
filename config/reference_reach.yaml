# Single-process reference loop on 'reach' (csil-ros reference --config ...): push's arm
# without the puck, targets over the half-annulus of radius 0.22-0.52 m, success within 4 cm
# at the last step (sim_bridge/tasks/reach.py). The learner is config/experiment_reach.yaml's:
# push's settings plus the reward in the actor's objective, beta 0.2 and no reward refinement.
task: reach
method: csil            # csil | csil_mlp | csil_no_refine | sqil | bc | sac
seed: 0
demo_episodes: 10       # scripted-expert demonstrations, a new set per seed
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
  finetune:
    reward_in_q: true     # the actor climbs r(s, a) + gamma E[V(s')] with r differentiated
    beta: 0.2             # KL weight to pi_BC, below 1/3 = alpha for the 3-d action
    refine_reward: false  # the reward stays pi_BC's: refinement took reach_narrow's lift back
