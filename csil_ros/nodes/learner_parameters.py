"""
The learner node's parameter table: node settings, then every CSIL field as a dotted parameter.

The CSIL hyperparameters are generated from the dataclasses of csil_ros/core/config.py (their
defaults, and the description table below, which a test holds to exactly the fields), so the
node cannot drift from the core. A params file nests them
(``bc: {steps: 10000}`` is the parameter ``bc.steps``); ``learner_config`` turns the values
back into a LearnerConfig with learner_config_from_dict.
"""

from dataclasses import fields, MISSING
from pathlib import Path

from csil_ros.core.config import (BCConfig, CriticConfig, CriticPretrainConfig, FinetuneConfig,
                                  learner_config_from_dict, LearnerConfig, METHODS,
                                  PolicyConfig, ReplayConfig, STATIONARY_ACTIVATIONS)
import torch

INT_MAX = 2**31 - 1
SECTIONS = {'policy': PolicyConfig, 'critic': CriticConfig, 'bc': BCConfig,
            'critic_pretrain': CriticPretrainConfig, 'finetune': FinetuneConfig,
            'replay': ReplayConfig}
# Node parameters that stand for a config field (one name each, not two that could disagree).
NODE_OWNED_FIELDS = {'replay.min_online_transitions': 'min_online_transitions'}
UNIT_RATE = (0.0, 1.0)

# dotted field -> (description with unit, (low, high) or None)
FIELD_DOCS = {
    'policy.kind': ("'hetstat' (stationary features, CSIL), 'mlp', 'flow' (stationary spline "
                    "flow), 'flow_mlp', 'flow_matching' (stationary velocity) or "
                    "'flow_matching_mlp'; forced to 'mlp' by method csil_mlp; must match "
                    'pretrained_policy', None),
    'policy.hidden_sizes': ('widths of the policy torso layers, units (ELU after each)', None),
    'policy.bottleneck': ('width of the HetStat torso output, units', (1, 65536)),
    'policy.num_features': ('HetStat stationary features, an even count', (2, 1 << 20)),
    'policy.activation': (f'periodic activation of the stationary features, one of '
                          f'{", ".join(STATIONARY_ACTIVATIONS)}', None),
    'policy.log_lengthscale_init': ('initial log input scale of the HetStat features, log '
                                    'of observation units (trainable)', (-20.0, 20.0)),
    'policy.prior_variance': ('pre-tanh variance ceiling of the HetStat policy, pre-tanh '
                              'action units squared', (1e-6, 100.0)),
    'policy.variance_floor': ('pre-tanh variance floor of the Gaussian policies (and so the '
                              'sharpest coherent reward), pre-tanh action units squared; the '
                              'reference 1e-5', (1e-8, 1.0)),
    'policy.mlp_log_std_min': ('lowest log-std of the MLP policy, log pre-tanh action units',
                               (-20.0, 5.0)),
    'policy.mlp_log_std_max': ('highest log-std of the MLP policy, log pre-tanh action units',
                               (-20.0, 5.0)),
    'policy.flow_layers': ('rational-quadratic spline layers of the flow policies, layers',
                           (1, 64)),
    'policy.flow_bins': ('bins of each spline of the flow policies, bins', (2, 1024)),
    'policy.flow_matching_steps': ('Euler steps of the flow-matching ODE for samples and '
                                   'likelihoods, steps', (1, 1024)),
    'policy.chunk': ('action chunk H, actions per policy call executed open loop by the policy '
                     'node (the policy emits H * d values, the critic bootstraps after the '
                     'chunk with discount**H); 1 = one action per step; must match '
                     'pretrained_policy', (1, 1000)),
    'critic.hidden_size': ('width of both critic hidden layers, units', (1, 65536)),
    'critic.num_critics': ('critics reduced with min (1 as the reference, 2 = twin)', (1, 16)),
    'critic.per_head_bellman': ('each critic head regressed to the target (SAC, TD3) instead '
                                'of their minimum (the reference)', None),
    'bc.steps': ('behavioural cloning Adam steps, steps (0 keeps the untrained policy)',
                 (0, INT_MAX)),
    'bc.batch_size': ('demonstration transitions per BC step, transitions', (1, INT_MAX)),
    'bc.learning_rate': ('Adam learning rate of BC, per step', UNIT_RATE),
    'bc.flow_mode_weight': ('spline-flow kinds only: weight of the squared error of the '
                            'deterministic action added to the likelihood BC loss (0 = the '
                            "seed's plain likelihood; without it a Hopper flow fell within 21 "
                            'steps), unitless', (0.0, 1e6)),
    'critic_pretrain.steps': ('SARSA critic pretraining steps on the demonstrations, steps '
                              '(coherent methods only)', (0, INT_MAX)),
    'critic_pretrain.batch_size': ('demonstration transitions per critic pretraining step, '
                                   'transitions', (1, INT_MAX)),
    'critic_pretrain.learning_rate': ('Adam learning rate of critic pretraining, per step',
                                      UNIT_RATE),
    'finetune.discount': ('discount factor gamma per environment step, unitless',
                          (0.0, 0.9999)),
    'finetune.tau': ('Polyak rate of the target critic per update, unitless', (0.0, 1.0)),
    'finetune.beta': ('weight of the KL to the BC policy, unitless; CSIL needs beta < 1 / '
                      'action_dim', (0.0, 100.0)),
    'finetune.actor_learning_rate': ('Adam learning rate of the actor, per update', UNIT_RATE),
    'finetune.actor_warmup_updates': ('deviation from the reference (0 = reference: none): '
                                      'updates over which the actor learning rate ramps '
                                      'linearly up to actor_learning_rate, updates',
                                      (0, INT_MAX)),
    'finetune.critic_learning_rate': ('Adam learning rate of the critic, per update',
                                      UNIT_RATE),
    'finetune.reward_learning_rate': ('SGD learning rate of the reward model refinement, per '
                                      'update', UNIT_RATE),
    'finetune.jacobian_penalty': ('weight of the critic action-gradient penalty on '
                                  'demonstrations, unitless', (0.0, 1e6)),
    'finetune.refine_reward': ('refine the coherent reward online (false for method '
                               'csil_no_refine)', None),
    'finetune.online_log_ratio_floor': ('clip of the log ratio in the refinement KL estimate, '
                                        'nats', (-100.0, 0.0)),
    'finetune.reward_in_q': ('deviation from the reference (off = reference): the critic '
                             'learns only the continuation gamma E[V(next state)] and the '
                             'actor adds the reward model coherent reward differentiated '
                             'through the action', None),
    'finetune.reward_grad_clip': ('deviation from the reference (0 = reference: none): the '
                                  'largest gradient norm of a reward model refinement step, '
                                  'for non-stationary reward models; policy kinds mlp and '
                                  'flow_mlp turn 0 into 10, without which they diverge',
                                  (0.0, 1e9)),
    'finetune.entropy_init': ('initial entropy temperature of SQIL and SAC, unitless',
                              (1e-9, 1e3)),
    'finetune.entropy_learning_rate': ('Adam learning rate of the SQIL/SAC temperature, per '
                                       'update', UNIT_RATE),
    'replay.online_capacity': ('online FIFO replay capacity, transitions', (1, INT_MAX)),
    'replay.online_batch_size': ('online transitions per update, transitions', (1, INT_MAX)),
    'replay.demo_batch_size': ('demonstration transitions per update, transitions',
                               (1, INT_MAX)),
    'variance_precision': ("HetStat variance GEMM precision: 'float32' (the same numbers on "
                           "every CPU), 'bfloat16' or 'auto' (bf16 where native: faster, but "
                           "results then depend on the CPU's instruction set)", None),
}

# name -> (default, description with unit, (low, high) or None, read-only)
NODE_PARAMETERS = {
    'method': ('csil', f'one of {", ".join(m for m in METHODS if m != "sac")} (sac is refused: '
               'transition rows carry no environment reward); bc publishes the BC policy only',
               None, True),
    'pretrained_policy': ('', 'path of a policy .safetensors (Learner.export_policy) used '
                          "instead of BC; '' = BC pretraining on the demonstrations", None, True),
    'run_dir': ('runs/learner', 'folder of checkpoint.pt, tensorboard/ and policy.safetensors; '
                'a checkpoint there is resumed', None, True),
    'seed': (0, 'seed of network initialisation and minibatch sampling', (0, INT_MAX), True),
    'device': ('cpu', "'cpu', 'cuda', 'cuda:N' or 'auto' (cuda when available)", None, True),
    'torch_threads': (1, 'torch CPU threads of the worker, threads (0 = one per core)',
                      (0, 1024), True),
    'updates_per_transition': (1.0, 'updates per online transition after the warm-up, updates '
                               'per transition (samples-per-insert ratio)', (1e-4, 1e4), True),
    'min_online_transitions': (ReplayConfig.min_online_transitions,
                               'online transitions before the first update, transitions '
                               '(collected by the BC policy)', (1, INT_MAX), True),
    'insert_tolerance': (50, 'transitions a paced producer may run ahead of the next update '
                         '(accept_until = transitions that allow the next update + this), '
                         'transitions', (0, INT_MAX), True),
    'publish_every_updates': (100, 'publish weights after this many updates, updates (0 = '
                              'only by time)', (0, INT_MAX), True),
    'publish_every_s': (5.0, 'publish weights this often while updates happen, s (0 = only by '
                        'update count)', (0.0, 86400.0), True),
    'checkpoint_every_updates': (5000, 'checkpoint after this many updates, updates (0 = only '
                                 'after pretraining and at shutdown)', (0, INT_MAX), True),
    'metrics_every_updates': (50, 'TensorBoard metrics every this many updates and pretraining '
                              'steps, updates (a stop request is served at the same points '
                              'during pretraining)', (1, INT_MAX), True),
    'status_period_s': (0.2, 'period of /csil/learner/status, s', (0.01, 60.0), True),
    'diagnostics_period_s': (1.0, 'period of /diagnostics, s', (0.1, 60.0), True),
    'resync_period_s': (2.0, 'request the replay after the last held replay_seq this often '
                        'while the stream is silent, s', (0.1, 3600.0), True),
    'episode_topics': (['policy/episodes'], 'episode report topics of the policy nodes, for '
                       'the coherent reward / return correlation in TensorBoard', None, True),
}


def _default(spec):
    value = spec.default if spec.default is not MISSING else spec.default_factory()
    return list(value) if isinstance(value, tuple) else value


def config_fields() -> dict:
    """Return {dotted name: dataclass field} of every LearnerConfig field a parameter carries."""
    entries = {spec.name: spec for spec in fields(LearnerConfig)
               if spec.name not in SECTIONS and spec.name not in NODE_PARAMETERS}
    entries.update({f'{section}.{spec.name}': spec for section, cls in SECTIONS.items()
                    for spec in fields(cls)})
    return {name: spec for name, spec in entries.items() if name not in NODE_OWNED_FIELDS}


def _generated_parameters() -> dict:
    # A field without an entry in FIELD_DOCS still becomes a parameter (a new core option must
    # not break the node); test_learner_node checks that the table and the fields agree.
    return {name: (_default(spec), *FIELD_DOCS.get(
                name, (f'LearnerConfig field {name} (csil_ros/core/config.py)', None)), True)
            for name, spec in config_fields().items()}


PARAMETERS = {**NODE_PARAMETERS, **_generated_parameters()}


def resolve_device(requested: str) -> str:
    """Return the device string for LearnerConfig: 'auto' becomes 'cuda' where available."""
    if requested == 'auto':
        return 'cuda' if torch.cuda.is_available() else 'cpu'
    return requested


def learner_config(values: dict) -> LearnerConfig:
    """Build the LearnerConfig from the declared values {name: value}."""
    if values['method'] == 'sac':
        raise ValueError('method sac learns from environment rewards, which transition rows '
                         'do not carry; use csil, csil_mlp, csil_no_refine, sqil or bc')
    nested = {'method': values['method'], 'seed': values['seed'],
              'device': resolve_device(values['device']),
              'torch_threads': values['torch_threads']}
    for name, value in values.items():
        section, _, key = name.partition('.')
        if key and section in SECTIONS:
            nested.setdefault(section, {})[key] = value
        elif name in LearnerConfig.__dataclass_fields__ and name not in nested:
            nested[name] = value
    for field_name, node_name in NODE_OWNED_FIELDS.items():
        section, _, key = field_name.partition('.')
        nested.setdefault(section, {})[key] = values[node_name]
    return learner_config_from_dict(nested)


def run_paths(run_dir: str) -> dict:
    """Return the files of a run folder."""
    root = Path(run_dir).expanduser()
    return {'root': root, 'checkpoint': root / 'checkpoint.pt',
            'policy': root / 'policy.safetensors', 'tensorboard': root / 'tensorboard',
            'diverged': root / 'diverged.json'}  # written by a worker whose update diverged
