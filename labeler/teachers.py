"""Scripted teachers: BPref's "irrational" teachers as seeded functions of two segments' rewards.

A teacher compares σ⁰ (left) and σ¹ (right) from the per-step rewards r⁰, r¹ [H] and answers a
:class:`~pbrl.bus.schema.Choice`. With R = Σ_t r_t (the segment return):

    oracle      LEFT if R⁰ > R¹, RIGHT if R⁰ < R¹, EQUAL on an exact tie
    stochastic  LEFT with probability sigmoid(β·(R⁰ − R¹)), else RIGHT
    myopic      oracle on R_γ = Σ_t γ^(H−1−t)·r_t: the last step has weight 1, earlier ones less
    mistake     the oracle's answer, LEFT and RIGHT swapped with probability ε
    skip        SKIP (decline) when max(R⁰, R¹) < skip_threshold, else the oracle's answer
    equal       EQUAL when |R⁰ − R¹| < equal_threshold, else the oracle's answer

The thresholds are absolute, in units of segment return. BPref sets them to
ε × (recent average episode return) × H / (episode length); e.g. ε = 0.1 with an average
HalfCheetah return of 3000 over 1000 steps and H = 50 gives 0.1 × 3000 × 50 / 1000 = 15.

Randomness comes from ``numpy.random.default_rng((seed, hash(query_id)))``, so a teacher's answer
to a query depends only on its config, the seed and the query: relabeling a log gives the same
labels whatever order the queries come in.

Label rewards. Where the environment's reward says nothing (CartPole pays +1 for every step, the
failing one too), ``label_reward: failure`` makes the teacher compare
``step_reward`` per step plus ``failure_reward`` on a segment's last step when the episode
*terminated* there. A segment does not carry a terminated flag, so the labeler finds out by
replaying that last step in the query's environment (:class:`FailureProbe`): it sets the state
before the step (qpos/qvel for MuJoCo, ``env.unwrapped.state = obs`` for classic control), applies
the logged action and reads ``terminated``.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from labeler.config import SCRIPTED, LabelerConfig
from pbrl.config import ConfigError
from pbrl.bus.schema import Choice, PreferenceQuery, Segment, unpack


def segment_return(rewards: np.ndarray, gamma: float = 1.0) -> float:
    """Σ_t γ^(H−1−t)·r_t: with γ < 1 the later steps weigh more (the myopic teacher)."""
    r = np.asarray(rewards, np.float64).reshape(-1)
    if gamma == 1.0:
        return float(r.sum())
    weights = gamma ** np.arange(len(r) - 1, -1, -1, dtype=np.float64)
    return float(weights @ r)


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def _oracle(r0: float, r1: float) -> int:
    return Choice.LEFT if r0 > r1 else Choice.RIGHT if r0 < r1 else Choice.EQUAL


def key_rng(seed: int, key: str) -> np.random.Generator:
    """A generator that depends only on the seed and a key such as the query id."""
    digest = hashlib.blake2b(key.encode(), digest_size=8).digest()
    return np.random.default_rng((seed, int.from_bytes(digest, "little")))


def choose(cfg: LabelerConfig, r0: np.ndarray, r1: np.ndarray, rng: np.random.Generator) -> int:
    """The Choice ``cfg.teacher`` makes between σ⁰ and σ¹ with per-step rewards r0, r1 [H]."""
    kind = cfg.teacher
    if kind == "myopic":
        return _oracle(segment_return(r0, cfg.gamma), segment_return(r1, cfg.gamma))
    R0, R1 = segment_return(r0), segment_return(r1)
    if kind == "oracle":
        return _oracle(R0, R1)
    if kind == "stochastic":
        return Choice.LEFT if rng.random() < _sigmoid(cfg.beta * (R0 - R1)) else Choice.RIGHT
    if kind == "mistake":
        choice = _oracle(R0, R1)
        if choice != Choice.EQUAL and rng.random() < cfg.epsilon:
            choice = Choice.RIGHT if choice == Choice.LEFT else Choice.LEFT
        return choice
    if kind == "skip":
        return Choice.SKIP if max(R0, R1) < cfg.skip_threshold else _oracle(R0, R1)
    if kind == "equal":
        return Choice.EQUAL if abs(R0 - R1) < cfg.equal_threshold else _oracle(R0, R1)
    raise ValueError(f"{kind!r} is not a scripted teacher ({', '.join(SCRIPTED)})")


class FailureProbe:
    """Tells whether a segment's episode terminated at its last step, by replaying that step."""

    def __init__(self):
        self._envs: dict = {}

    def _env(self, env_id: str):
        env = self._envs.get(env_id)
        if env is None:
            import gymnasium as gym

            from pbrl import envs

            try:
                env = envs.make(env_id)
            except gym.error.Error as exc:
                raise ConfigError(f"label_reward failure: cannot make env {env_id!r}: {exc}") from None
            self._envs[env_id] = env
        env.reset(seed=0)  # clears the termination and time-limit state of the previous replay
        return env

    def terminated(self, env_id: str, segment: Segment) -> bool:
        env = self._env(env_id)
        base = env.unwrapped
        action = unpack(segment.action, "action")[-1]
        qpos, qvel = unpack(segment.qpos, "qpos"), unpack(segment.qvel, "qvel")
        if qpos.size:
            base.set_state(qpos[-1], qvel[-1])
        elif hasattr(base, "state"):
            base.state = np.array(unpack(segment.obs, "obs")[-1], dtype=np.float64)
        else:
            raise ConfigError(
                f"label_reward failure: segments of {env_id} carry no qpos/qvel and the env keeps "
                "no .state to set, so the last step cannot be replayed; use label_reward: env")
        if np.issubdtype(action.dtype, np.integer) or action.ndim == 0:
            action = int(np.asarray(action).reshape(-1)[0])
        _, _, terminated, _, _ = env.step(action)
        return bool(terminated)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


class Teacher:
    """A scripted labeler's decision rule: ``label(query) -> Choice``."""

    def __init__(self, cfg: LabelerConfig):
        if cfg.teacher not in SCRIPTED:
            raise ConfigError(f"labeler.teacher {cfg.teacher!r} is not a scripted teacher "
                              f"({', '.join(SCRIPTED)})")
        self.cfg = cfg
        self._probe = FailureProbe() if cfg.label_reward == "failure" else None

    def rewards(self, env_id: str, segment: Segment) -> np.ndarray:
        """The per-step rewards [H] the teacher judges a segment by."""
        env_reward = unpack(segment.env_reward, "env_reward").astype(np.float64).reshape(-1)
        if self._probe is None:
            return env_reward
        r = np.full(len(env_reward), self.cfg.step_reward, np.float64)
        if len(r) and self._probe.terminated(env_id, segment):
            r[-1] += self.cfg.failure_reward
        return r

    def label(self, query: PreferenceQuery) -> int:
        r0 = self.rewards(query.env_id, query.left)
        r1 = self.rewards(query.env_id, query.right)
        if len(r0) == 0 or len(r1) == 0:
            raise ValueError(f"query {query.query_id}: a segment has no env_reward to judge by")
        return choose(self.cfg, r0, r1, key_rng(self.cfg.seed, query.query_id))

    def close(self) -> None:
        if self._probe is not None:
            self._probe.close()
