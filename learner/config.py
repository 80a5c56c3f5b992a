"""The learner's hyperparameters: one typed place per algorithm.

YAML section ``learner:`` holds LearnerConfig keys plus one sub-section per algorithm, named as
``algo`` names it (``sac:``, ``ppo:``; the names are pbrl.algorithms' ``POLICY_LEARNERS``):

    learner:
      algo: sac
      env: HalfCheetah-v5
      total_env_steps: 100000
      sac: {batch_size: 256, utd_ratio: 1.0}
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass

from pbrl.algorithms import POLICY_LEARNERS
from pbrl.config import ENV_SPEC, ConfigError, from_dict
from pbrl import devices, envs


@dataclass
class SACConfig:
    """Defaults that work on MuJoCo locomotion (Haarnoja et al. 2018; CleanRL's sac_continuous)."""

    hidden: list[int] = field(default_factory=lambda: [256, 256])
    batch_size: int = 256
    lr: float = 3e-4                 # actor and critics
    alpha_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    buffer_size: int = 1_000_000
    learning_starts: int = 5000      # env steps in the buffer before the first update
    utd_ratio: float = 1.0           # gradient updates per env step, held by the learner
    alpha_init: float = 1.0
    target_entropy: float | None = None  # None: -action_dim
    # PEBBLE's unsupervised pre-training: after learning_starts, this many env steps of updates on
    # the state-entropy reward log(1 + ‖s' − s'_k‖) (pbrl/nets/state_entropy.py); 0: off
    unsup_steps: int = 0
    unsup_k: int = 5                 # the k of the k-th nearest neighbour
    unsup_states: int = 10_000       # buffer states drawn as the neighbours of each batch
    reset_critic: bool = True        # reinitialise the critics when pre-training ends
    # RUNE: train on r̂_mean + β_t r̂_std, β_t = rune_beta0 · (1 − rune_decay)^env_steps; 0: off
    rune_beta0: float = 0.0
    rune_decay: float = 1e-5
    # QPA's hybrid experience replay: this share of each batch from the newest transitions (the
    # last hybrid_recent, or 0: the last hybrid_recent_episodes full-length episodes' worth), the
    # rest from the whole buffer; 0: off
    hybrid_fraction: float = 0.0
    hybrid_recent: int = 0
    hybrid_recent_episodes: int = 10
    compile: bool = False            # the update step through torch.compile (CUDA graphs on a GPU)

    def __post_init__(self):
        for name in ("unsup_steps", "rune_beta0", "rune_decay", "hybrid_recent"):
            if getattr(self, name) < 0:
                raise ConfigError(f"learner.sac.{name} must be >= 0, not {getattr(self, name)}")
        for name in ("unsup_k", "unsup_states", "hybrid_recent_episodes", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"learner.sac.{name} must be at least 1, not {getattr(self, name)}")
        if self.unsup_k > self.unsup_states:
            raise ConfigError(f"learner.sac.unsup_k {self.unsup_k} exceeds unsup_states {self.unsup_states}")
        if not 0.0 <= self.hybrid_fraction <= 1.0:
            raise ConfigError(f"learner.sac.hybrid_fraction must be in [0, 1], not {self.hybrid_fraction}")
        if self.rune_decay >= 1.0:
            raise ConfigError(f"learner.sac.rune_decay must be below 1, not {self.rune_decay}")


@dataclass
class PPOConfig:
    """CleanRL's ppo_continuous_action defaults for MuJoCo, with PrefPPO's additions (Christiano
    et al. 2017): normalised observations and rewards, and the critic refit on a new reward model."""

    hidden: list[int] = field(default_factory=lambda: [64, 64])
    lr: float = 3e-4
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    epochs: int = 10
    minibatch_size: int = 64
    rollout_steps: int = 2048        # env steps (all actors) per policy update
    entropy_coeff: float = 0.0
    critic_coeff: float = 0.5
    max_grad_norm: float = 0.5
    normalize_advantage: bool = True
    max_policy_lag: int = 1          # chunks acted by a policy more than this many versions old are discarded
    obs_norm: bool = True            # running mean/std observation normaliser inside the policy (its
                                     # statistics travel with the weights; the critic shares it)
    reward_norm: bool = True         # scale the trained-on reward by the running std of its
                                     # discounted return, clipped to ±10 (CleanRL's NormalizeReward)
    value_refit_epochs: int = 5      # critic-only epochs on a rollout whose rewards come from a newer
                                     # reward model than the last update's; 0: off


REWARDS = ("env", "model", "untrained")


@dataclass
class LearnerConfig:
    algo: str = "sac"
    env: str = field(default="HalfCheetah-v5", metadata=ENV_SPEC)
    reward: str = "env"              # env: the environment's own reward (true-reward baseline);
                                     # model: the reward service's newest model, evaluated here;
                                     # untrained: a fixed untrained model (the zero-label control)
    relabel: str = "buffer"          # SAC in model mode: relabel the whole buffer on each new
                                     # version (PEBBLE), or stale transitions at "sample" time
    seed: int = 0
    total_env_steps: int = 0         # stop after consuming this many env steps (0: run until stopped)
    publish_every_updates: int = 100 # SAC: weights go out every this many gradient updates
    eval_every_steps: int = 10_000   # evaluation episodes on the true reward every N env steps
    eval_episodes: int = 5           # (by the evaluator role, which reads them from this section)
    evaluate_in_loop: bool = False   # evaluate inside the training loop instead (debugging alone)
    window_chunks: int = 8           # chunks of one actor waiting in the learner at most
    metrics_interval_s: float = 2.0
    torch_threads: int = 1
    device: str = "auto"             # auto (CUDA when torch sees one), cpu, cuda, cuda:N
    save_weights: str = ""           # at the end, write the final PolicyWeights (protobuf) to this file
    resume_from: str = ""            # a run's MCAP log: start from its last weights and transitions
    resume_warmup_updates: int = 1000  # SAC: updates owed at once after resuming (fresh critics)
    sac: SACConfig = field(default_factory=SACConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self):
        self.env = envs.key(self.env)
        devices.check(self.device, "learner.device")
        if self.algo not in POLICY_LEARNERS:
            raise ConfigError(f"learner.algo {self.algo!r} must be {' or '.join(POLICY_LEARNERS)}")
        if self.reward not in REWARDS:
            raise ConfigError(f"learner.reward {self.reward!r} must be {', '.join(REWARDS)}")
        if self.relabel not in ("buffer", "sample"):
            raise ConfigError(f"learner.relabel {self.relabel!r} must be buffer or sample")


_SECTIONS = {f.name for f in fields(LearnerConfig) if is_dataclass(f.default_factory)}
if _SECTIONS != set(POLICY_LEARNERS):
    raise ImportError(f"learner.config's algorithm sections {sorted(_SECTIONS)} are not pbrl.algorithms' "
                      f"POLICY_LEARNERS {sorted(POLICY_LEARNERS)}")


@dataclass
class EvaluatorConfig:
    """The evaluator's keys (learner/evaluator.py), read from the learner's section so that it
    evaluates what the learner trains, on the schedule the run's config gives."""
    env: str = field(default="HalfCheetah-v5", metadata=ENV_SPEC)
    seed: int = 0
    reward: str = "env"              # model / untrained: also score the episodes with r̂
    eval_every_steps: int = 10_000   # evaluate once the learner's env steps pass each multiple
    eval_episodes: int = 5
    metrics_interval_s: float = 2.0
    torch_threads: int = 1

    def __post_init__(self):
        self.env = envs.key(self.env)
        if self.eval_episodes < 1:
            raise ConfigError(f"learner.eval_episodes must be at least 1, not {self.eval_episodes}")
        if self.eval_every_steps < 0:
            raise ConfigError(f"learner.eval_every_steps must be >= 0, not {self.eval_every_steps}")

    @classmethod
    def from_learner_section(cls, values: dict) -> "EvaluatorConfig":
        """From the learner's section (its other keys are the learner's: checked by the learner)."""
        mine = {f.name for f in fields(cls)}
        return from_dict(cls, {k: v for k, v in values.items() if k in mine}, "learner")
