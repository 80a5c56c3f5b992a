"""The learner process: consumes trajectory chunks, trains an :class:`Algorithm`, publishes weights.

The process shell (:class:`Learner`) owns the bus, flow control, reward labeling, metrics and
resuming (evaluation is the evaluator role's, learner/evaluator.py; ``evaluate_in_loop`` keeps it
here for single-process debugging); the algorithm (``ALGORITHMS[cfg.algo]``: learner/sac.py, learner/ppo.py) owns
its training rules: what data it takes when, and when an update is due.

Flow control. Chunks wait in a queue until the algorithm can take them (SAC: while its
update-to-data ratio allows; PPO: always). On ``flow/credits`` the learner grants each actor the
chunk sequence numbers it may publish: at most ``window_chunks`` of an actor's chunks wait here,
so memory stays bounded.
"""

from __future__ import annotations

import collections
import logging
import os
import time
from pathlib import Path
from typing import Callable, Protocol

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer
from torchrl.modules import ProbabilisticActor

from learner.config import LearnerConfig
from learner.evaluator import evaluate
from learner.ppo import PPO
from learner.rewards import RewardModelSource, UntrainedReward, relabel_buffer, relabel_stale
from learner.sac import SAC
from learner.transitions import chunk_to_transitions
from pbrl import envs
from pbrl.algorithms import POLICY_LEARNERS
from pbrl.bus import schema as S
from pbrl.bus import topics as T
from pbrl.bus import validate as V
from pbrl.bus.session import CACHE_MODELS, Bus
from pbrl.nets.policy import PolicySpec, from_message, state_message, to_message

log = logging.getLogger(__name__)


class Algorithm(Protocol):
    """What the learner shell needs of a training algorithm; the algorithm keeps its own rules.

    A new algorithm is one file with a class like this, its entry in pbrl/algorithms.py's
    ``POLICY_LEARNERS`` (its policy network, whether it takes discrete actions, seed steps, log-probs),
    its class in ``ALGORITHMS`` and its hyperparameter section (named as the entry) in
    :class:`learner.config.LearnerConfig`; a new kind of policy network also needs its builder in
    pbrl/nets/policy.py's ``NETWORKS``, which the actors share.
    The shell loop: while ``can_take()``, each queued chunk that the algorithm ``accepts`` is
    labeled with the run's reward and ``add``-ed (refused ones count as discarded steps); while
    ``update_due()``, ``update`` runs, and every ``updates_per_version`` updates the policy goes
    out as a new version.
    """

    spec: PolicySpec               # of ``policy``, sent with its weights
    policy: ProbabilisticActor     # the network whose weights the actors act with
    updates: int                   # progress: gradient updates (SAC), iterations (PPO)
    updates_per_version: int       # updates between two published policy versions
    buffer: ReplayBuffer | None    # stored transitions that a new reward model relabels; None: none
    device: torch.device           # where the buffer and the update live

    @classmethod
    def build(cls, env: gym.Env, cfg: LearnerConfig) -> Algorithm:
        """For ``env`` (a probe instance), from the learner's config and the algorithm's section."""

    def can_take(self) -> bool:
        """Whether the algorithm takes another chunk now."""

    def accepts(self, transitions: TensorDict, policy_version: int) -> bool:
        """Whether a chunk is fit to train on, the published policy being at ``policy_version``."""

    def add(self, transitions: TensorDict) -> None:
        """Take a chunk's transitions [T], labeled."""

    def update_due(self) -> bool:
        """Whether the data taken asks for an update now."""

    def update(self, relabel: Callable[[TensorDict], TensorDict] | None = None) -> dict[str, float | torch.Tensor]:
        """One update; ``relabel(batch)`` brings stale rewards of the transitions trained on up to
        date first. Returns the losses to report (0-dim tensors may stay on the device: the shell
        reads them only when it reports)."""

    def reward_model_taken(self) -> None:
        """A new reward model labels the data from now on (the buffer, if any, is relabeled)."""

    def resumed(self, warmup_updates: int) -> None:
        """A resumed run's logged transitions were added (into ``buffer``, if any): set the
        progress accounting so that ``warmup_updates`` updates are due at once."""


# one class per name of pbrl.algorithms' POLICY_LEARNERS
ALGORITHMS: dict[str, type[Algorithm]] = {"sac": SAC, "ppo": PPO}
if set(ALGORITHMS) != set(POLICY_LEARNERS):
    raise ImportError(f"learner.learner's ALGORITHMS {sorted(ALGORITHMS)} are not pbrl.algorithms' "
                      f"POLICY_LEARNERS {sorted(POLICY_LEARNERS)}")


class HostWeights:
    """The policy's weights copied into host memory without waiting for the device: ``start``
    queues the copies (into pinned buffers, non-blocking, behind the updates already queued) and
    an event; ``take`` gives the message once they have landed. On the CPU the copy is immediate."""

    def __init__(self, policy: torch.nn.Module):
        self.policy = policy
        self.cuda = next(policy.parameters()).device.type == "cuda"
        self._host: dict[str, torch.Tensor] | None = None
        self._event = None
        self._fields: dict | None = None

    def busy(self) -> bool:
        return self._fields is not None

    def start(self, version: int, **fields) -> None:
        state = self.policy.state_dict()
        if self._host is None:
            self._host = {k: torch.empty(v.shape, dtype=v.dtype, pin_memory=self.cuda) for k, v in state.items()}
        for k, v in state.items():
            self._host[k].copy_(v.detach(), non_blocking=self.cuda)
        if self.cuda:
            self._event = torch.cuda.Event()
            self._event.record()
        self._fields = {"version": version, **fields}

    def take(self, spec: PolicySpec) -> S.PolicyWeights | None:
        if self._fields is None or (self._event is not None and not self._event.query()):
            return None
        fields, self._fields, self._event = self._fields, None, None
        return state_message(self._host, spec, **fields)


class Learner:
    def __init__(self, bus: Bus, cfg: LearnerConfig):
        self.bus = bus
        self.cfg = cfg
        torch.set_num_threads(cfg.torch_threads)
        probe = envs.make(cfg.env)
        self.algo: Algorithm = ALGORITHMS[cfg.algo].build(probe, cfg)
        self.env_spec = V.EnvSpec.of_env(probe, cfg.env)
        probe.close()
        self.rewards: RewardModelSource | None = None
        device = self.algo.device  # the reward model lives beside the buffer
        if cfg.reward == "model":
            self.rewards = RewardModelSource(bus, self.env_spec, device)
        elif cfg.reward == "untrained":
            self.rewards = UntrainedReward(self.env_spec, cfg.seed, device=device)
        if self.rewards is not None and self.rewards.model is not None:
            self.algo.reward_model_taken()
        self.relabeled = 0              # transitions relabeled by newer reward models
        self.version = 0
        self.env_steps = 0              # steps taken from the queue, discarded ones included
        self.discarded_steps = 0        # steps the algorithm refused (PPO: acted by a too old policy)
        self.pending: collections.deque = collections.deque()
        self.last_seq: dict[tuple[str, int], int] = {}       # per actor: last chunk received
        self.waiting: dict[tuple[str, int], int] = collections.defaultdict(int)  # chunks pending
        self.lags: collections.deque = collections.deque(maxlen=64)
        self.last_losses: dict[str, float | torch.Tensor] = {}
        self._host_weights = HostWeights(self.algo.policy)
        self.last_eval: float | None = None
        self.last_eval_success: float | None = None
        self.last_eval_predicted: float | None = None
        self.last_eval_steps = -1
        self.random_return: float | None = None  # a random policy on the evaluation episodes
        self.next_eval = 0  # the first evaluation is of the initial policy
        self.train_returns: collections.deque = collections.deque(maxlen=20)
        self.train_predicted: collections.deque = collections.deque(maxlen=20)  # r̂ as trained on
        self._episode_acc: dict[tuple[str, int], np.ndarray] = collections.defaultdict(lambda: np.zeros(2))
        self._updates_at_publish = 0
        self._chunks = bus.subscribe(bus.topics.traj_all, S.TrajectoryChunk, capacity=64,
                                     check=lambda chunk, key: V.check_chunk(chunk, key, self.env_spec))
        self._latest = bus.serve(bus.topics.policy_latest)
        self._weights = bus.publisher(bus.topics.policy_weights, cache=CACHE_MODELS)
        self._credits = bus.publisher(bus.topics.flow_credits)
        self._metrics = bus.publisher(bus.topics.metrics(bus.process_id))
        self._credits_dirty = True
        self._last_credit_t = 0.0

    # -- bus

    def weights_message(self, final: bool = False) -> S.PolicyWeights:
        return to_message(self.algo.policy, self.algo.spec, self.version,
                          learner_step=self.updates, env_steps=self.env_steps, final=final)

    def publish_weights(self, final: bool = False) -> None:
        """Publish the current policy now (waits for the device)."""
        self._weights.put(self.weights_message(final))
        self._updates_at_publish = self.updates

    def _publish_when_copied(self) -> None:
        """A new version: its weights go out once their copy to host memory has landed, so the
        update loop never waits for the device to publish."""
        if self._host_weights.busy():
            return  # the previous version is still on its way: this one goes out later
        self.version += 1
        self._updates_at_publish = self.updates
        self._host_weights.start(self.version, learner_step=self.updates, env_steps=self.env_steps)

    def _publish_copied(self) -> None:
        msg = self._host_weights.take(self.algo.spec)
        if msg is not None:
            self._weights.put(msg)

    @property
    def updates(self) -> int:
        return self.algo.updates

    def serve_queries(self) -> None:
        while (query := self._latest.get(timeout=0)) is not None:
            self.bus.reply(query, self.weights_message())
            query.drop()

    def publish_credits(self) -> None:
        now = time.monotonic()
        since = now - self._last_credit_t
        # on change (at most 50 Hz), and every half second for actors the learner has not heard of
        if not ((self._credits_dirty and since > 0.02) or since > 0.5):
            return
        window = self.cfg.window_chunks
        msg = S.FlowControl(window_chunks=window)
        for key, seq in self.last_seq.items():
            granted = seq + 1 + max(0, window - self.waiting[key])
            msg.credits.add(source_id=key[0], incarnation=key[1], granted_seq=granted, received_seq=seq)
        self._credits.put(msg)
        self._credits_dirty = False
        self._last_credit_t = now

    def receive(self, wait_s: float = 0.0) -> None:
        got = self._chunks.drain(64)
        if not got and wait_s:
            item = self._chunks.get(timeout=wait_s)
            got = [item] if item is not None else []
        for item in got:
            with self.bus.refusals.guard(item.key):
                self._receive_one(item)

    def _receive_one(self, item) -> None:
        td = chunk_to_transitions(item.msg, item.key)
        h = item.msg.header
        key = (h.source_id, h.incarnation)
        self.pending.append((key, item.msg.env_index, td))
        self.last_seq[key] = max(self.last_seq.get(key, -1), int(h.seq))
        self.waiting[key] += 1
        self._credits_dirty = True

    # -- taking chunks

    def _track_returns(self, key, env_index: int, td) -> None:
        """Episode returns of the actors' episodes: on the env reward and on the reward trained on."""
        acc_key = (key[0], env_index)
        rewards = np.stack([td["env_reward"].numpy().reshape(-1),
                            td["next", "reward"].numpy().reshape(-1)], axis=1)
        done = td["next", "done"].squeeze(-1).numpy()
        start = 0
        for t in np.flatnonzero(done):
            self._episode_acc[acc_key] += rewards[start:t + 1].sum(0)
            true, trained = self._episode_acc.pop(acc_key)
            self.train_returns.append(float(true))
            self.train_predicted.append(float(trained))
            start = t + 1
        self._episode_acc[acc_key] += rewards[start:].sum(0)

    def _take(self) -> None:
        """Move pending chunks into training as far as the algorithm allows."""
        while self.pending:
            if not self.algo.can_take():
                break
            key, env_index, td = self.pending.popleft()
            if self.algo.accepts(td, self.version):
                self.algo.add(self._labeled(td))
            else:
                self.discarded_steps += td.shape[0]
            self._track_returns(key, env_index, td)
            acted = td["policy_version"][td["policy_version"] >= 0]
            if acted.numel():
                self.lags.append(float(self.version - acted.float().mean()))
            self.env_steps += td.shape[0]
            self.waiting[key] -= 1
            self._credits_dirty = True

    def _labeled(self, td):
        return self.rewards.label(td) if self.rewards is not None else td

    # -- training

    def take_reward_model(self) -> None:
        """A new reward-model version: PEBBLE relabels the whole replay buffer with it."""
        if self.rewards is None or not self.rewards.poll():
            return
        self.algo.reward_model_taken()
        if self.algo.buffer is not None and self.cfg.relabel == "buffer":
            started = time.monotonic()
            n = relabel_buffer(self.algo.buffer, self.rewards)
            self.relabeled += n
            log.info("relabeled %d transitions with reward model v%d in %.2f s", n,
                     self.rewards.model.version, time.monotonic() - started)

    def _train(self) -> bool:
        if not self.algo.update_due():
            return False
        # stored transitions relabel lazily (relabel: sample); an on-policy rollout always does
        lazy = self.rewards is not None and (self.cfg.relabel == "sample" or self.algo.buffer is None)
        self.last_losses = self.algo.update(
            (lambda batch: relabel_stale(batch, self.rewards)) if lazy else None)
        if self.updates - self._updates_at_publish >= self.algo.updates_per_version:
            self._publish_when_copied()
        return True

    def metrics(self, updates_per_s: float | None = None, steps_per_s: float | None = None) -> None:
        """Publish metrics; the rates only where a measuring window gave them."""
        m = S.Metrics(role="learner", step=self.env_steps)
        values = {"env_steps": self.env_steps, "updates": self.updates, "policy_version": self.version,
                  "pending_chunks": len(self.pending), "discarded_steps": self.discarded_steps,
                  **{k: float(v) for k, v in self.last_losses.items()}}
        if updates_per_s is not None:
            values["updates_per_s"] = updates_per_s
            values["env_steps_per_s"] = steps_per_s
        if self.lags:
            values["policy_lag"] = float(np.mean(self.lags))
        if self.train_returns:
            values["train_return"] = float(np.mean(self.train_returns))
        if self.last_eval is not None:
            values["eval_return"] = self.last_eval
            values["eval_env_steps"] = self.last_eval_steps
            if self.last_eval_success is not None:
                values["eval_success"] = self.last_eval_success
        if self.random_return is not None:
            values["eval_random_return"] = self.random_return
        if self.rewards is not None:
            if self.train_predicted:
                values["train_predicted_return"] = float(np.mean(self.train_predicted))
            if self.last_eval_predicted is not None:
                values["eval_predicted_return"] = self.last_eval_predicted
            values["reward_model_version"] = self.rewards.model.version if self.rewards.model else 0
            values["relabeled_transitions"] = self.relabeled
        m.values.update(values)
        m.values.update(self.bus.refusals.as_metrics())
        self._metrics.put(m)

    def evaluate_now(self) -> None:
        """Evaluation inside the training loop (``evaluate_in_loop``), on a CPU copy of the policy."""
        if self.random_return is None:
            self.random_return = evaluate(None, self.cfg.env, self.cfg.eval_episodes, seed=10_000 + self.cfg.seed)[0]
        model = self.rewards.model if self.rewards is not None else None
        policy, _ = from_message(self.weights_message())
        self.last_eval, self.last_eval_predicted, self.last_eval_success = evaluate(
            policy, self.cfg.env, self.cfg.eval_episodes, seed=10_000 + self.cfg.seed,
            reward_model=model)
        self.last_eval_steps = self.env_steps
        log.info("env steps %d: eval return %.1f%s", self.env_steps, self.last_eval,
                 f" (r̂ v{model.version}: {self.last_eval_predicted:.1f})" if model is not None else "")
        self.metrics()

    def maybe_evaluate(self) -> None:
        if self.cfg.evaluate_in_loop and self.cfg.eval_every_steps and self.env_steps >= self.next_eval:
            self.next_eval += self.cfg.eval_every_steps
            self.evaluate_now()

    def resume(self, path: str) -> None:
        """Continue a run from its log: the last published policy weights, and (an algorithm with
        a replay buffer) every logged transition in the buffer, labeled by the current reward
        model; the algorithm then owes ``resume_warmup_updates`` at once."""
        from pbrl.log.reader import LogReader
        from pbrl.nets.policy import from_message

        last = None
        steps = 0
        with LogReader(path) as reader:
            for m in reader.messages([T.POLICY_WEIGHTS, T.TRAJ_ALL]):
                if m.topic.endswith("/policy/weights"):
                    last = m.msg
                    continue
                try:
                    V.check_chunk(m.msg, m.topic, self.env_spec)
                except V.Refused as exc:
                    log.warning("resume: skipping a logged chunk: %s", exc)
                    continue
                td = chunk_to_transitions(m.msg, m.topic)
                steps += td.shape[0]
                if self.algo.buffer is not None:
                    self.algo.add(self._labeled(td))
        if last is not None:
            from_message(last, self.algo.policy)
            self.version = int(last.version)
        self.env_steps = steps
        self.next_eval = steps
        self.algo.resumed(self.cfg.resume_warmup_updates)
        buffer = self.algo.buffer
        log.info("resumed from %s: policy version %d, %d logged env steps%s", path, self.version, steps,
                 f", {len(buffer)} transitions in the buffer" if buffer is not None else "")

    def run(self, stop) -> None:
        if self.cfg.resume_from:
            self.resume(self.cfg.resume_from)
        self.publish_weights()
        last_t, last_updates, last_steps = time.monotonic(), 0, 0
        done = False
        while not stop.is_set() and not done:
            self.receive()
            self.serve_queries()
            self.take_reward_model()
            self._take()
            self.publish_credits()
            if not self._train() and not self.pending:
                self.receive(wait_s=0.01)  # idle: wait for data instead of spinning
            self._publish_copied()
            self.maybe_evaluate()
            done = bool(self.cfg.total_env_steps) and self.env_steps >= self.cfg.total_env_steps \
                and not self.algo.update_due()
            now = time.monotonic()
            if now - last_t >= self.cfg.metrics_interval_s:
                self.metrics((self.updates - last_updates) / (now - last_t),
                             (self.env_steps - last_steps) / (now - last_t))
                last_t, last_updates, last_steps = now, self.updates, self.env_steps
        if done:
            if self.cfg.evaluate_in_loop and self.last_eval_steps != self.env_steps:
                self.evaluate_now()
            log.info("finished at %d env steps, %d updates", self.env_steps, self.updates)
        self._publish_copied()
        self.version += 1
        self.publish_weights(final=done)
        self.metrics()
        if self.cfg.save_weights:
            self.save_weights(self.cfg.save_weights)

    def save_weights(self, path: str) -> None:
        """The current policy as an encoded PolicyWeights message (``pbrl.nets.policy.from_message``
        rebuilds it), written atomically."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_bytes(S.encode(self.weights_message()))
        os.replace(tmp, target)
        log.info("final weights (version %d) in %s", self.version, target)
