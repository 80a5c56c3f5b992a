"""The ``actor:`` section of a run's config: light (no torch, no gymnasium), so a supervisor can
check a run's settings without loading the actor."""

from __future__ import annotations

from dataclasses import dataclass, field

from pbrl import envs
from pbrl.config import ENV_SPEC


@dataclass
class ActorConfig:
    env: str = field(default="HalfCheetah-v5", metadata=ENV_SPEC)
    num_envs: int = 1
    chunk_steps: int = 64
    seed: int = 0
    seed_steps: int = 0          # random actions for this actor's first steps (SAC warm-up)
    window_chunks: int = 0       # chunks granted before the learner says otherwise (0: 4 per env)
    max_steps: int = 0           # stop after this many env steps (0: run until stopped)
    torch_threads: int = 1
    metrics_interval_s: float = 2.0
    stall_s: float = 10.0        # blocked this long on an unchanged grant: assume chunks were lost

    def __post_init__(self):
        self.env = envs.key(self.env)   # a spec (pbrl.envs): an id, or a mapping with kwargs, wrappers
