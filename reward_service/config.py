"""The reward service's one typed config: the ``reward_service:`` section of ``--config``.

Every key can be overridden with ``--set KEY=VALUE``; unknown keys and bad values are refused by
name (``pbrl.config.ConfigError``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pbrl import devices, envs
from pbrl.config import ENV_SPEC, ConfigError
from pbrl.nets import REWARD_MODELS
from reward_service import extensions
from reward_service.acquisition import names as acquisition_names
from reward_service.fit_methods import in_package, package_settings, registered, settings_of

RETRAIN_MODES = ("scratch", "finetune")
LABEL_SCHEDULES = ("rounds", "hyperbolic", "inverse_quadratic", "christiano")
SHORT_TAILS = ("drop", "pad")
MAX_REPEAT_PAIR = 100_000   # copies of the repeated pair: candidates are scored [K, N] at once


@dataclass
class RewardServiceConfig(*package_settings()):   # the keys of reward_service/fit_methods/'s methods
    extensions: list = field(default_factory=list)  # modules or .py files imported before the rest is
                                       # checked, where out-of-tree acquisition functions and fit
                                       # methods register (reward_service/extensions.py)
    seed: int = 0
    torch_threads: int = 1
    device: str = "auto"               # auto | cpu | cuda | cuda:N: where the ensemble trains, serves
                                       # reward/predict and scores candidates (auto: CUDA if torch sees it)
    env: str = field(default="", metadata=ENV_SPEC)  # the run's env spec (pbrl.envs): chunks must fit its sizes
                                       # ("": the first chunk's sizes are the pool's)
    max_predict_rows: int = 100_000    # rows of one reward/predict request

    # the model: K MLP members r̂(s,a), or r̂(s) with state_only; or (model: transformer, offline
    # refits only: pbrl offline reward / policy) K Preference Transformers (pbrl.nets.preference_transformer)
    model: str = "mlp"                 # mlp | transformer
    ensemble_size: int = 3
    hidden_sizes: list = field(default_factory=lambda: [64, 64])
    state_only: bool = False
    transformer_embed_dim: int = 32    # the paper's causal transformer: 256 wide, 1 layer, 4 heads;
    transformer_layers: int = 1        # 32 wide keeps a refit to seconds on a CPU
    transformer_heads: int = 4         # must divide transformer_embed_dim

    # training (Bradley-Terry cross-entropy; ties are 0.5)
    lr: float = 1e-3
    weight_decay: float = 0.0
    minibatch_size: int = 64
    epochs: int = 50
    early_stopping_patience: int = 0   # epochs without a better early-stopping accuracy; 0: all epochs
    early_stopping_fraction: float = 0.1  # of the training labels (by query id, not the held-out ones)
                                       # that choose the early-stopping epoch instead of training
    heldout_fraction: float = 0.1      # labels kept out of training, chosen by query id
    bootstrap: bool = True             # each member on its own resample of the labels
    error_model_rate: float = 0.0      # 0.1: the labeler answers at random 10% of the time
    retrain: str = "scratch"           # "scratch": reinitialise every update; "finetune"
    max_labels: int = 0                # train on the most recent N labels only; 0: all
    train_every_labels: int = 0        # also refit after this many new labels; 0: per batch only
    norm_samples: int = 10000          # recent pool steps for the normaliser and agreement
    crop_min: int = 0                  # temporal cropping (SURF, QPA): train each pair on sub-segments
    crop_max: int = 0                  # of one random length in [crop_min, crop_max] at independent
                                       # offsets in σ⁰, σ¹ (held-out accuracy on full ones); 0/0: off
    fit_methods: dict = field(default_factory=dict)  # an extension's fit methods to run, by name,
                                       # with their settings: {name: {key: value}} (the methods of
                                       # reward_service/fit_methods/ have flat keys: surf, rime_alpha, ...)

    # the segment pool
    segment_length: int = 50
    short_tail: str = "drop"           # an episode's last < segment_length steps: drop or pad
    pool_size: int = 5000              # segments kept (the most recent)

    # query selection
    acquisition: str = "disagreement"
    oversampling: int = 10             # candidates = oversampling * acquisition_size pairs
    acquisition_size: int = 10
    refit_between_acquisitions: bool = True
    near_on_policy_episodes: int = 10
    queue_size: int = 0                # refill the queue below this; 0: acquisition_size
    repeat_pair: int = 0               # Repeated CartPole (the thesis's §6.5): this many copies of one
                                       # fixed pair join every acquisition's candidates, and metrics
                                       # repeat_pair/* count the queries that ask it again; 0: off

    # the label budget
    budget_total: int = 0              # 0: unlimited
    budget_per_round: int = 0          # 0: no per-round limit
    round_every_steps: int = 0         # env steps per round; 0: next round when one is answered
    budget_schedule: list = field(default_factory=list)  # [[env_steps, labels], ...] ceiling
    first_round_steps: int = 0         # no labels before this env step (PEBBLE's pre-training); round
                                       # 1 begins here, later rounds every round_every_steps after it
    label_schedule: str = "rounds"     # how the budget comes: "rounds" (budget_per_round each round);
                                       # "hyperbolic", "inverse_quadratic" (imitation's query schedules,
                                       # rate 1/(1+x), 1/(1+x²) over the fraction x of the period),
                                       # "christiano" (rate c/(T+c), T env steps): budget_total spread over
                                       # first_round_steps..schedule_steps (queries.LabelBudget)
    schedule_steps: int = 0            # the run's total env steps, by which a schedule has given all
                                       # of budget_total (pbrl local: its steps); unused by "rounds"
    initial_label_fraction: float = 0.0  # this fraction of budget_total at first_round_steps, before the
                                       # schedule's share (imitation's initial_comparison_frac)
    christiano_scale_steps: int = 5_000_000  # c of "christiano" (5e6: the paper's Atari runs; 2e6 MuJoCo)

    # leases and reporting
    lease_s: float = 60.0              # a pull's lease when it asks for none
    max_lease_s: float = 900.0         # a longer lease_s is cut to this (labeler.human_lease_s: 600)
    max_leases_per_labeler: int = 16   # live leases one labeler id may hold; a pull beyond gets no
                                       # query, so no labeler can hold every pending one; 0: no cap
    metrics_interval_s: float = 2.0

    def __post_init__(self):
        extensions.load(self.extensions, "reward_service.extensions")
        if self.env:
            self.env = envs.key(self.env)
        devices.check(self.device, "reward_service.device")
        if self.acquisition not in acquisition_names():
            raise ConfigError(f"reward_service.acquisition {self.acquisition!r} is not one of "
                              f"{', '.join(acquisition_names())}")
        self._check_model()
        if self.retrain not in RETRAIN_MODES:
            raise ConfigError(f"reward_service.retrain {self.retrain!r} is not one of {', '.join(RETRAIN_MODES)}")
        if self.short_tail not in SHORT_TAILS:
            raise ConfigError(f"reward_service.short_tail {self.short_tail!r} is not one of {', '.join(SHORT_TAILS)}")
        positive = ("ensemble_size", "minibatch_size", "epochs", "segment_length", "pool_size",
                    "oversampling", "acquisition_size", "near_on_policy_episodes", "norm_samples",
                    "torch_threads", "max_predict_rows", "christiano_scale_steps")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"reward_service.{name} must be at least 1, not {getattr(self, name)}")
        for name in ("early_stopping_patience", "max_labels", "train_every_labels", "queue_size",
                     "budget_total", "budget_per_round", "round_every_steps", "first_round_steps",
                     "schedule_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"reward_service.{name} must be >= 0, not {getattr(self, name)}")
        if not all(isinstance(h, int) and h >= 1 for h in self.hidden_sizes):
            raise ConfigError(f"reward_service.hidden_sizes must be a list of positive integers, "
                              f"not {self.hidden_sizes!r}")
        if not 0.0 <= self.heldout_fraction < 1.0:
            raise ConfigError(f"reward_service.heldout_fraction must be in [0, 1), not {self.heldout_fraction}")
        if not 0.0 <= self.error_model_rate < 1.0:
            raise ConfigError(f"reward_service.error_model_rate must be in [0, 1), not {self.error_model_rate}")
        if not (math.isfinite(self.max_lease_s) and self.max_lease_s > 0):
            raise ConfigError(f"reward_service.max_lease_s must be a number of seconds > 0, not {self.max_lease_s}")
        if isinstance(self.max_leases_per_labeler, bool) or not isinstance(self.max_leases_per_labeler, int) \
                or self.max_leases_per_labeler < 0:
            raise ConfigError(f"reward_service.max_leases_per_labeler must be a whole number >= 0 (0: no "
                              f"cap), not {self.max_leases_per_labeler!r}")
        if not 0 < self.lease_s <= self.max_lease_s:
            raise ConfigError(f"reward_service.lease_s must be in (0, max_lease_s={self.max_lease_s}], "
                              f"not {self.lease_s}")
        if (self.crop_min, self.crop_max) != (0, 0) and not (
                1 <= self.crop_min <= self.crop_max <= self.segment_length):
            raise ConfigError(f"reward_service.crop_min and crop_max must be both 0 (no cropping) or "
                              f"1 <= crop_min <= crop_max <= segment_length={self.segment_length}, not "
                              f"crop_min={self.crop_min}, crop_max={self.crop_max}")
        self._check_fit_methods()
        self._check_label_schedule()
        self._check_repeat_pair()
        points = self.budget_schedule
        if points and not (
            all(isinstance(p, (list, tuple)) and len(p) == 2 for p in points)
            and all(b[0] > a[0] and b[1] >= a[1] for a, b in zip(points, points[1:]))
        ):
            raise ConfigError("reward_service.budget_schedule must be [[env_steps, labels], ...] with "
                              f"env_steps increasing and labels not decreasing, not {points!r}")

    def _check_model(self) -> None:
        if self.model not in REWARD_MODELS:
            raise ConfigError(f"reward_service.model {self.model!r} is not one of {', '.join(REWARD_MODELS)}")
        for name in ("transformer_embed_dim", "transformer_layers", "transformer_heads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"reward_service.{name} must be a whole number >= 1, not {value!r}")
        if self.transformer_embed_dim % self.transformer_heads:
            raise ConfigError(f"reward_service.transformer_heads={self.transformer_heads} must divide "
                              f"transformer_embed_dim={self.transformer_embed_dim}")

    def _check_repeat_pair(self) -> None:
        n = self.repeat_pair
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_REPEAT_PAIR:
            raise ConfigError(f"reward_service.repeat_pair must be a whole number in [0, {MAX_REPEAT_PAIR}]: "
                              f"the copies of one fixed pair added to every acquisition's candidates "
                              f"(the thesis: 50, beside 50 candidates; 0: off), not {n!r}")

    def _check_label_schedule(self) -> None:
        if self.label_schedule not in LABEL_SCHEDULES:
            raise ConfigError(f"reward_service.label_schedule {self.label_schedule!r} is not one of "
                              f"{', '.join(LABEL_SCHEDULES)}")
        if not 0.0 <= self.initial_label_fraction <= 1.0:
            raise ConfigError(f"reward_service.initial_label_fraction must be in [0, 1], "
                              f"not {self.initial_label_fraction}")
        if self.initial_label_fraction and not self.budget_total:
            raise ConfigError(f"reward_service.initial_label_fraction={self.initial_label_fraction} is a "
                              "fraction of budget_total, which is 0 (unlimited): set budget_total")
        if self.label_schedule == "rounds":
            return
        if not self.budget_total:
            raise ConfigError(f"reward_service.label_schedule={self.label_schedule} spreads budget_total "
                              "over the run, and budget_total is 0 (unlimited): set budget_total")
        if self.schedule_steps <= self.first_round_steps:
            raise ConfigError(
                f"reward_service.label_schedule={self.label_schedule} needs schedule_steps, the run's "
                f"total env steps (pbrl local sets it from --steps), above first_round_steps="
                f"{self.first_round_steps}; it is {self.schedule_steps}: set reward_service.schedule_steps")

    def _check_fit_methods(self) -> None:
        if not 0.0 <= self.early_stopping_fraction < 1.0:
            raise ConfigError(f"reward_service.early_stopping_fraction must be in [0, 1), "
                              f"not {self.early_stopping_fraction}")
        methods = registered()
        if not isinstance(self.fit_methods, dict):
            raise ConfigError(f"reward_service.fit_methods must be a mapping of method names to their "
                              f"settings, not {self.fit_methods!r}")
        for name, settings in self.fit_methods.items():
            if name not in methods:
                raise ConfigError(f"reward_service.fit_methods: no fit method {name!r}; the registered ones "
                                  f"are {', '.join(methods)}")
            if in_package(methods[name]):
                raise ConfigError(f"reward_service.fit_methods: {name!r} is set by its own keys in "
                                  f"reward_service (its {methods[name].Config.__name__})")
            if not isinstance(settings, dict):
                raise ConfigError(f"reward_service.fit_methods.{name} must be a mapping of keys, not {settings!r}")
        for cls in methods.values():
            settings = settings_of(cls, self)
            if settings is not None:
                cls.check(settings, self)

    @property
    def queue_target(self) -> int:
        return self.queue_size or self.acquisition_size
