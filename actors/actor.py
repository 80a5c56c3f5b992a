"""The actor: steps N gymnasium environments with the newest policy it holds and publishes one
fixed-length TrajectoryChunk per environment every ``chunk_steps`` steps.

Per step t of an environment a chunk holds obs[t], action[t], the env's own reward, the
terminated/truncated flags, the MuJoCo state (qpos, qvel, time) at obs[t], the episode id and
step, and the policy version that acted (-1 for random actions); for PPO the action's
log-probability. The next observation of a transition is obs[t+1] inside the chunk, and is stored
explicitly (next_obs, next_obs_step) where the episode ended or the chunk ends.

Backpressure: the learner's FlowControl grants the chunk sequence numbers this actor may publish;
the actor waits at the end of a round of chunks until the next one is granted.
"""

from __future__ import annotations

import logging
import time

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from actors.config import ActorConfig
from pbrl import envs
from pbrl.algorithms import POLICY_LEARNERS
from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.bus.session import CACHE_CHUNKS, Bus
from pbrl.nets.policy import PolicySpec, act, from_message

log = logging.getLogger(__name__)


def mujoco_state(env: gym.Env) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(qpos, qvel, time) of a MuJoCo-based env, None for any other env."""
    physics = envs.physics(env)
    if physics is None:
        return None
    data = physics.data
    return np.array(data.qpos), np.array(data.qvel), float(data.time)


class _EnvTrack:
    """One environment's episode bookkeeping and the chunk being filled."""

    def __init__(self, env: gym.Env, index: int, seed: int):
        self.env = env
        self.index = index
        # every episode is reset with a seed of its own, recorded per step: with its actions, the
        # seed re-simulates an episode of an env that has no physics state to render from
        self._seeds = np.random.default_rng(seed)
        self.reset()
        env.action_space.seed(seed)
        self.episode_id = 0
        self.episode_step = 0
        self.episode_return = 0.0
        self.clear()

    def reset(self) -> None:
        self.reset_seed = int(self._seeds.integers(2**31 - 1))
        self.obs, _ = self.env.reset(seed=self.reset_seed)

    def clear(self) -> None:
        self.rows: dict[str, list] = {k: [] for k in (
            "obs", "action", "env_reward", "terminated", "truncated", "episode_id", "episode_step",
            "policy_version", "qpos", "qvel", "sim_time", "log_prob", "reset_seed", "success")}
        self.next_obs: list[np.ndarray] = []
        self.next_obs_step: list[int] = []

    def __len__(self) -> int:
        return len(self.rows["obs"])


class Actor:
    def __init__(self, bus: Bus, cfg: ActorConfig):
        self.bus = bus
        self.cfg = cfg
        torch.set_num_threads(cfg.torch_threads)
        self.tracks = []
        for i in range(cfg.num_envs):
            env = envs.make(cfg.env)
            self.tracks.append(_EnvTrack(env, i, cfg.seed * 1000 + i))
        self.env_spec = V.EnvSpec.of_env(self.tracks[0].env, cfg.env)
        self.window = cfg.window_chunks or 4 * cfg.num_envs
        self.granted_seq = self.window
        self.policy = None
        self.spec = None
        self.policy_version = -1
        self.learner_incarnation = None
        self.blocked_since: float | None = None
        self.learner_received: int | None = None   # newest chunk seq the learner says it has
        self.steps = 0
        self.episode_returns: list[float] = []
        self._chunks = bus.publisher(bus.topics.traj(bus.process_id), cache=CACHE_CHUNKS)
        self._metrics = bus.publisher(bus.topics.metrics(bus.process_id))
        self._weights = bus.subscribe(bus.topics.policy_weights, S.PolicyWeights, capacity=2, ring=True,
                                      check=self._check_weights)
        self._credits = bus.subscribe(bus.topics.flow_credits, S.FlowControl, capacity=4, ring=True,
                                      check=V.check_flow_control)

    def _check_weights(self, msg: S.PolicyWeights, key: str) -> None:
        """Weights are adopted only if their policy acts in this actor's env."""
        V.check_policy_spec(msg, key, self.env_spec)

    # -- inputs

    def fetch_latest_policy(self) -> None:
        """A late joiner asks the learner for its current weights."""
        for reply in self.bus.query(self.bus.topics.policy_latest, S.PolicyWeights, timeout=3.0,
                                    check=self._check_weights):
            with self.bus.refusals.guard(reply.key):
                self._take_weights(reply.msg)

    def _take_weights(self, msg: S.PolicyWeights) -> None:
        # a restarted learner counts versions from 0 again: its weights replace the old learner's
        same_learner = msg.header.incarnation == self.learner_incarnation
        if self.policy is not None and same_learner and msg.version <= self.policy_version:
            return
        spec = PolicySpec.from_json(msg.spec_json)
        try:
            self.policy, self.spec = from_message(msg, self.policy if spec == self.spec else None)
        except ValueError as exc:  # the spec passed its check, the tensors do not fit it
            raise V.Refused(self.bus.topics.policy_weights, "tensors", str(exc)) from None
        self.policy_version = int(msg.version)
        self.learner_incarnation = msg.header.incarnation
        log.debug("policy version %d", self.policy_version)

    def poll(self) -> None:
        for got in self._weights.drain():
            with self.bus.refusals.guard(got.key):
                self._take_weights(got.msg)
        for got in self._credits.drain():
            with self.bus.refusals.guard(got.key):
                self._take_credit(got.msg)

    def _take_credit(self, msg: S.FlowControl) -> None:
        if msg.window_chunks:
            self.window = int(msg.window_chunks)
        for credit in msg.credits:
            if credit.source_id == self.bus.process_id and credit.incarnation == self.bus.incarnation:
                self.granted_seq = int(credit.granted_seq)
                self.learner_received = int(credit.received_seq)
                return
        # the learner has none of our chunks (they were lost, or it restarted): a fresh window
        self.granted_seq = max(self.granted_seq, self._chunks.seq + self.window)

    def _check_stall(self) -> None:
        """Chunks lost on the way (a link that went down) are never granted back: when the learner
        has not received our newest chunks for ``stall_s``, they are lost: open a new window. (A
        learner that has them all and is just slow is waited for.)"""
        now = time.monotonic()
        if self.learner_received is not None and self.learner_received >= self._chunks.seq - 1:
            self.blocked_since = None
            return
        if self.blocked_since is None:
            self.blocked_since = now
        elif now - self.blocked_since > self.cfg.stall_s:
            log.warning("no new grant for %.0f s at chunk %d: chunks were lost on the way; "
                        "opening a new window", now - self.blocked_since, self._chunks.seq)
            self.granted_seq = self._chunks.seq + self.window
            self.blocked_since = None

    @property
    def needs_policy(self) -> bool:
        """PPO cannot act without its policy's log-probabilities; SAC acts randomly first."""
        return self.policy is None and self.cfg.seed_steps <= self.steps

    @property
    def blocked(self) -> bool:
        """At the start of a round of chunks, the next chunk must be granted."""
        return len(self.tracks[0]) == 0 and self._chunks.seq >= self.granted_seq

    # -- stepping

    def step(self) -> None:
        """One step of every environment; publishes the chunks that are full."""
        obs = np.stack([t.obs for t in self.tracks]).astype(np.float32)
        random = self.policy is None or self.steps < self.cfg.seed_steps
        if random:
            actions = [t.env.action_space.sample() for t in self.tracks]
            log_probs = np.zeros(len(self.tracks), np.float32)
            version = -1
        else:
            with set_exploration_type(ExplorationType.RANDOM):
                batch, log_probs = act(self.policy, obs)
            actions = list(batch)
            version = self.policy_version
        for track, a, lp in zip(self.tracks, actions, log_probs):
            self._step_one(track, a, float(lp), version)
        self.steps += len(self.tracks)
        if len(self.tracks[0]) >= self.cfg.chunk_steps:
            for track in self.tracks:
                self._publish(track)

    def _step_one(self, track: _EnvTrack, action, log_prob: float, version: int) -> None:
        state = mujoco_state(track.env)
        env_action = action
        if isinstance(track.env.action_space, gym.spaces.Box):
            env_action = np.clip(action, track.env.action_space.low, track.env.action_space.high)
        next_obs, reward, terminated, truncated, info = track.env.step(env_action)
        rows = track.rows
        rows["obs"].append(track.obs)
        rows["action"].append(action)
        rows["env_reward"].append(reward)
        rows["terminated"].append(terminated)
        rows["truncated"].append(truncated)
        rows["episode_id"].append(track.episode_id)
        rows["episode_step"].append(track.episode_step)
        rows["policy_version"].append(version)
        rows["log_prob"].append(log_prob)
        rows["reset_seed"].append(track.reset_seed)
        if "success" in info:
            rows["success"].append(bool(info["success"]))
        if state is not None:
            rows["qpos"].append(state[0])
            rows["qvel"].append(state[1])
            rows["sim_time"].append(state[2])
        track.episode_return += float(reward)
        track.episode_step += 1
        done = terminated or truncated
        if done or len(track) == self.cfg.chunk_steps:
            track.next_obs.append(next_obs)
            track.next_obs_step.append(len(track) - 1)
        if done:
            self.episode_returns.append(track.episode_return)
            track.episode_id += 1
            track.episode_step = 0
            track.episode_return = 0.0
            track.reset()
        else:
            track.obs = next_obs

    def _publish(self, track: _EnvTrack) -> None:
        r = track.rows
        chunk = S.TrajectoryChunk(env_id=self.cfg.env, env_index=track.index)
        S.pack(np.asarray(r["obs"], np.float32), chunk.obs)
        discrete = isinstance(track.env.action_space, gym.spaces.Discrete)
        S.pack(np.asarray(r["action"], np.int64 if discrete else np.float32), chunk.action)
        S.pack(np.asarray(r["env_reward"], np.float32), chunk.env_reward)
        S.pack(np.asarray(r["terminated"], bool), chunk.terminated)
        S.pack(np.asarray(r["truncated"], bool), chunk.truncated)
        S.pack(np.asarray(r["episode_id"], np.int64), chunk.episode_id)
        S.pack(np.asarray(r["episode_step"], np.int64), chunk.episode_step)
        S.pack(np.asarray(r["policy_version"], np.int64), chunk.policy_version)
        S.pack(np.asarray(track.next_obs_step, np.int64), chunk.next_obs_step)
        S.pack(np.asarray(track.next_obs, np.float32), chunk.next_obs)
        S.pack(np.asarray(r["reset_seed"], np.int64), chunk.reset_seed)
        if len(r["success"]) == len(r["obs"]):
            S.pack(np.asarray(r["success"], bool), chunk.success)
        if r["qpos"]:
            S.pack(np.asarray(r["qpos"], np.float64), chunk.qpos)
            S.pack(np.asarray(r["qvel"], np.float64), chunk.qvel)
            S.pack(np.asarray(r["sim_time"], np.float64), chunk.sim_time)
        if self.spec is not None and POLICY_LEARNERS[self.spec.algo].log_probs:
            S.pack(np.asarray(r["log_prob"], np.float32), chunk.log_prob)
        self._chunks.put(chunk)
        track.clear()

    def publish_metrics(self, steps_per_s: float) -> None:
        m = S.Metrics(role="actor", step=self.steps)
        values = {"env_steps": self.steps, "env_steps_per_s": steps_per_s,
                  "policy_version": self.policy_version, "episodes": len(self.episode_returns),
                  "chunks": self._chunks.seq, "granted_chunks": self.granted_seq}
        if self.episode_returns:
            values["train_return"] = float(np.mean(self.episode_returns[-10:]))
        m.values.update(values)
        m.values.update(self.bus.refusals.as_metrics())
        self._metrics.put(m)

    def run(self, stop) -> None:
        self.fetch_latest_policy()
        last_t, last_steps = time.monotonic(), 0
        while not stop.is_set():
            if self.cfg.max_steps and self.steps >= self.cfg.max_steps:
                break
            self.poll()
            if self.needs_policy:
                got = self._weights.get(timeout=0.1)
                if got is not None:
                    with self.bus.refusals.guard(got.key):
                        self._take_weights(got.msg)
                continue
            if self.blocked:
                got = self._credits.get(timeout=0.05)
                if got is not None:
                    with self.bus.refusals.guard(got.key):
                        self._take_credit(got.msg)
                self._check_stall()
                continue
            self.blocked_since = None
            self.step()
            now = time.monotonic()
            if now - last_t >= self.cfg.metrics_interval_s:
                self.publish_metrics((self.steps - last_steps) / (now - last_t))
                last_t, last_steps = now, self.steps
