"""
Typed configuration of the CSIL core, one dataclass per concern.

Defaults are the authors' constants (csil-implementation.md, read from google-deepmind/csil at
f23a89b); a field that deviates says so.
"""

from dataclasses import asdict, dataclass, field
import math

from csil_ros.core.chunks import check_chunk

# Variance floor of the HetStat policy (sil/config.py): PolicyConfig.variance_floor's default.
MIN_VAR = 1e-5

POLICY_KINDS = ('hetstat', 'mlp', 'flow', 'flow_mlp', 'flow_matching', 'flow_matching_mlp')
GAUSSIAN_KINDS = ('hetstat', 'mlp')  # tanh-Gaussian policies: one loc and one std per action
STATIONARY_ACTIVATIONS = ('triangle', 'sin_cos', 'periodic_relu')
METHODS = ('csil', 'csil_mlp', 'csil_no_refine', 'sqil', 'bc', 'sac')


@dataclass
class PolicyConfig:
    """Architecture of a tanh-Gaussian policy (everything needed to rebuild it from weights)."""

    # 'hetstat' (stationary, CSIL), 'mlp' (SAC's heteroscedastic MLP), 'flow' (HetStat latent
    # and stationary spline flows, seed B.1), 'flow_mlp' (MLP latent and MLP-fed splines),
    # 'flow_matching' (velocity from stationary features, seed B.2) or 'flow_matching_mlp'
    kind: str = 'hetstat'
    hidden_sizes: tuple = (256, 256)  # torso widths, ELU after each (sil/networks.py)
    bottleneck: int = 12  # HetStat torso output, ELU-activated too
    num_features: int = 256  # HetStat stationary features (two phases of num_features / 2)
    activation: str = 'triangle'  # periodic activation of the stationary features
    log_lengthscale_init: float = -5.0  # HetStat input scaling exp(-5), trainable
    prior_variance: float = 0.75  # pre-tanh variance ceiling, ~ uniform prior after tanh
    # Pre-tanh variance under the square root of the HetStat std (the reference's MIN_VAR;
    # the MLP kinds add its root to their std): the most precise the policy, and so the
    # coherent reward, can be, and the bound V(s') is clipped at. A demonstrator
    # whose actions scatter more than the policy's BC fit says between its episodes (a noisy
    # teleoperator, few episodes) is better described by a floor near its noise variance.
    variance_floor: float = MIN_VAR
    mlp_log_std_min: float = -5.0  # MLP policy log-std range (Acme's ClampedScaleNormalTanh)
    mlp_log_std_max: float = 0.0
    flow_layers: int = 5  # rational-quadratic spline layers on [-1, 1] after the tanh (seed B.1)
    flow_bins: int = 8  # spline bins per layer (the seed does not say; zuko's default)
    flow_matching_steps: int = 8  # Euler steps of the flow-matching ODE (samples, likelihood)
    # Action chunk H (seed Section 3, csil_ros/core/chunks.py): the policy emits H robot actions
    # (H * d outputs) executed open loop; the critic takes them and bootstraps from the state
    # after the chunk with gamma**H. Part of the architecture, so a policy node reads it from
    # the weights. 1 = one action per step (the paper's experiments).
    chunk: int = 1

    def __post_init__(self):
        """Validate the fields."""
        self.hidden_sizes = tuple(int(h) for h in self.hidden_sizes)
        if self.kind not in POLICY_KINDS:
            raise ValueError(f'policy kind must be one of {POLICY_KINDS}, got {self.kind!r}')
        if self.activation not in STATIONARY_ACTIVATIONS:
            raise ValueError(
                f'activation must be one of {STATIONARY_ACTIVATIONS}, got {self.activation!r}')
        if self.num_features < 2 or self.num_features % 2:
            raise ValueError(f'num_features must be even and >= 2, got {self.num_features}')
        if not self.hidden_sizes or min(self.hidden_sizes) < 1 or self.bottleneck < 1:
            raise ValueError('hidden_sizes and bottleneck must be positive')
        if self.prior_variance <= 0.0:
            raise ValueError(f'prior_variance must be > 0, got {self.prior_variance}')
        if not 0.0 < self.variance_floor < self.prior_variance:
            raise ValueError(f'variance_floor must be in (0, prior_variance = '
                             f'{self.prior_variance}), got {self.variance_floor}')
        if self.mlp_log_std_min >= self.mlp_log_std_max:
            raise ValueError('mlp_log_std_min must be < mlp_log_std_max')
        if self.flow_matching_steps < 1:
            raise ValueError(f'flow_matching_steps must be >= 1, got {self.flow_matching_steps}')
        self.chunk = check_chunk(self.chunk)
        if self.flow_layers < 1 or self.flow_bins < 2:
            raise ValueError(f'flow_layers must be >= 1 and flow_bins >= 2, got '
                             f'{self.flow_layers}, {self.flow_bins}')

    def to_dict(self) -> dict:
        """Return a JSON-ready dict."""
        d = asdict(self)
        d['hidden_sizes'] = list(self.hidden_sizes)
        return d


@dataclass
class CriticConfig:
    """Critic network: Linear -> LayerNorm -> tanh -> Linear -> ELU -> Linear(1) on [s, a]."""

    hidden_size: int = 256  # both hidden layers (sil/networks.py critic)
    num_critics: int = 1  # 1 in the reference; 2 gives a twin critic reduced with min
    # False: the Bellman loss trains the minimum of the heads, as the reference does
    # (sil/learning.py, "reduce via min even for 1D"). True: each head is regressed to the
    # shared target, as SAC and TD3 do (the locomotion experts, sim_bridge/expert_training.py).
    per_head_bellman: bool = False


@dataclass
class BCConfig:
    """Phase 1: faithful behavioural cloning on the demonstrations."""

    steps: int = 25_000  # reference: 25k Adam steps
    batch_size: int = 256
    learning_rate: float = 1e-3
    # Spline-flow kinds only: weight of mean((T(tanh(loc)) - a)^2), the squared error of the
    # deterministic action, added to their likelihood loss. 0 is the seed's plain likelihood
    # (Algorithm 1), which on Hopper fits the rare start-of-episode states with a density whose
    # latent-mode image is off the data: its deterministic policy fell within 21 steps (return
    # 24 over 20 episodes, 10 demos, 25k steps); weight 10 gave 1923, and on push 0.36 success
    # against 0.34 unweighted (README, "Expressive policy classes"). The price: with a
    # multimodal demonstrator the deterministic action is pulled toward the conditional mean
    # (the density stays multimodal); bench figure2 sets 0, as the seed's figure does.
    flow_mode_weight: float = 10.0

    def __post_init__(self):
        """Reject a negative or non-finite mode weight here, not as NaN losses in Phase 1."""
        if not math.isfinite(self.flow_mode_weight) or self.flow_mode_weight < 0.0:
            raise ValueError(f'bc.flow_mode_weight must be finite and >= 0, got '
                             f'{self.flow_mode_weight}')


@dataclass
class CriticPretrainConfig:
    """Phase 2: SARSA critic pretraining on the demonstrations with the coherent reward."""

    steps: int = 5_000
    batch_size: int = 256
    learning_rate: float = 1e-4


# The reward-model gradient clip of the MLP-latent policy kinds (the csil_mlp ablation's mlp,
# and flow_mlp), set when finetune.reward_grad_clip is left at 0. With the reference's unclipped
# plain-SGD refinement their reward models diverge within 3-5 updates: on push with 10
# demonstrations the demonstrations' log q went from -3 to -3e6 in three updates and NaN at the
# fifth (BC drives the MLP's std to its floor, ~0.01, so one SGD step of lr 1e-3 overshoots);
# README "Expressive policy classes" measured 10 as enough there.
CLIPPED_REWARD_KINDS = ('mlp', 'flow_mlp')
MLP_REWARD_GRAD_CLIP = 10.0


@dataclass
class FinetuneConfig:
    """Phase 3: online soft actor-critic updates (CSIL, SQIL or SAC, chosen by method)."""

    discount: float = 0.99
    tau: float = 0.005  # Polyak rate of the target critic
    beta: float = 0.01  # KL-to-BC weight; CSIL needs beta < alpha = 1/d
    actor_learning_rate: float = 3e-4
    # Deviation option (0 = reference: none): updates over which the actor's learning rate
    # ramps linearly up to actor_learning_rate. Adam's first step moves every parameter by the
    # full rate along the gradient's sign: from Hopper BC (1.08) the reference scored 0.49
    # after one update, a 1000-update ramp 1.08-1.15 over the first 100, but 0.54 at 300
    # (`bench first-updates`, README "The first updates"): it removes the first-step knock,
    # not the later drift.
    actor_warmup_updates: int = 0
    critic_learning_rate: float = 3e-4
    reward_learning_rate: float = 1e-3  # plain SGD on the reward model (reference)
    jacobian_penalty: float = 1.0  # weight of sqrt(mean ||dQ/da||^2) on demo pairs
    refine_reward: bool = True  # CSIL's online reward refinement
    online_log_ratio_floor: float = -5.0  # clip in the KL estimator exp(-max(r, -5)) - 1 + r
    # Deviation option (off = reference): the critic learns only C(s, a) = gamma E[V(s')] and
    # the actor maximises r(s, a) + C(s, a) with r the reward model's coherent reward, whose
    # sharp action dependence (pi_BC std ~0.03 on push) a critic learnt from samples misses.
    reward_in_q: bool = False
    # Deviation option (0 = reference: none): the largest global gradient norm of the reward
    # model in a refinement step. Non-stationary reward models (mlp, flow_mlp) refined after a
    # 30-step BC reached NaN within a dozen updates in 6 of 12 runs; with 10, none in 250.
    # Policy kinds mlp and flow_mlp set it to MLP_REWARD_GRAD_CLIP when left at 0.
    reward_grad_clip: float = 0.0
    # SQIL / SAC temperature, tuned to a target entropy of -d (SAC's default); CSIL uses beta.
    entropy_init: float = 0.1
    entropy_learning_rate: float = 3e-4


@dataclass
class ReplayConfig:
    """Replay sizes and the per-update mix of demonstration and online transitions."""

    online_capacity: int = 1_000_000  # FIFO ring buffer
    online_batch_size: int = 256
    demo_batch_size: int = 256
    min_online_transitions: int = 10_000  # learning starts after this many (BC collects them)


@dataclass
class LearnerConfig:
    """Everything a learner needs, with the method that selects reward and regulariser."""

    method: str = 'csil'
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    critic_pretrain: CriticPretrainConfig = field(default_factory=CriticPretrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    seed: int = 0
    device: str = 'cpu'  # 'cpu', 'cuda' or 'cuda:N'; CUDA only when asked for
    torch_threads: int = 0  # 0 leaves torch's default
    # HetStat variance GEMM precision: 'float32', 'bfloat16', or 'auto' (bf16 where the hardware
    # multiplies it natively: AMX / AVX512-BF16, Ampere+ GPUs). float32 by default: a run then
    # gives the same numbers on every CPU, while bf16 kernels round differently per instruction
    # set (push d10 seed 0 after one update: 0.45 in float32 and on the earlier hosts, 0.60 in
    # bf16 on an AVX512-BF16 EPYC) for a 0-25 % faster update (README "Benchmarks").
    variance_precision: str = 'float32'

    def __post_init__(self):
        """Validate the method and apply what it implies."""
        if self.method not in METHODS:
            raise ValueError(f'method must be one of {METHODS}, got {self.method!r}')
        if self.method == 'csil_mlp':
            self.policy.kind = 'mlp'
        if self.method == 'csil_no_refine':
            self.finetune.refine_reward = False
        if self.policy.kind in CLIPPED_REWARD_KINDS and self.finetune.reward_grad_clip == 0:
            self.finetune.reward_grad_clip = MLP_REWARD_GRAD_CLIP


def method_uses_coherent_reward(method: str) -> bool:
    """Return whether the method's reward is CSIL's alpha log-ratio."""
    return method in ('csil', 'csil_mlp', 'csil_no_refine')


def learner_config_from_dict(values: dict) -> LearnerConfig:
    """Build a LearnerConfig from nested plain dicts (YAML), naming unknown keys."""
    sections = {
        'policy': PolicyConfig, 'critic': CriticConfig, 'bc': BCConfig,
        'critic_pretrain': CriticPretrainConfig, 'finetune': FinetuneConfig,
        'replay': ReplayConfig,
    }
    kwargs = {}
    for key, value in (values or {}).items():
        if key in sections:
            cls = sections[key]
            known = set(cls.__dataclass_fields__)
            unknown = sorted(set(value or {}) - known)
            if unknown:
                raise ValueError(
                    f'unknown keys in learner.{key}: {unknown}; known: {sorted(known)}')
            kwargs[key] = cls(**(value or {}))
        elif key in LearnerConfig.__dataclass_fields__:
            kwargs[key] = value
        else:
            known = sorted(LearnerConfig.__dataclass_fields__)
            raise ValueError(f'unknown learner key {key!r}; known: {known}')
    return LearnerConfig(**kwargs)
