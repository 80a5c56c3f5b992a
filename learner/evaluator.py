"""pbrl evaluator: evaluates the learner's policies as they are published, so the learner
never stops training to evaluate.

    pbrl evaluator --run RUN --env HalfCheetah-v5 [--set eval_every_steps=10000]

It reads the run's evaluation settings from the learner's config section (``env``, ``seed``,
``eval_every_steps``, ``eval_episodes``, ``reward``), subscribes to ``policy/weights`` and
evaluates the newest policy once the learner's env steps have passed the next multiple of
``eval_every_steps`` (the first policy it sees — it asks ``policy/latest`` when it starts — and
the learner's final one, always). Each
evaluation goes out on ``metrics/<id>`` (role ``evaluator``): ``eval_return`` (true reward),
``eval_env_steps`` and ``eval_policy_version`` (what was evaluated), ``eval_success`` where the env
reports success, ``eval_predicted_return`` (r̂ of the same episodes) on a learned or untrained
reward, ``eval_random_return`` (a random policy on the same episodes) and ``eval_seconds``; between
evaluations, every ``metrics_interval_s``, the count of evaluations and of refusals. After
the final policy (``PolicyWeights.final``) it exits: with the learner, it ends the run.

Policies arrive as untrusted messages: one that does not build (``from_message`` refuses it) is
counted in ``refused/*`` and skipped.
"""

from __future__ import annotations

import logging
import time

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from learner.config import EvaluatorConfig
from learner.rewards import RewardModelSource, UntrainedReward
from pbrl import envs
from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.bus.session import Bus, BusClosed
from pbrl.config import bus_config_from_args
from pbrl.nets.policy import act, from_message
from pbrl.process import StopSignal, role_parser, role_section

log = logging.getLogger(__name__)


def evaluate(policy, env_id: str, episodes: int, seed: int,
             reward_model=None) -> tuple[float, float | None, float | None]:
    """Mean return of the deterministic policy (a CPU module) over ``episodes`` on the
    environment's reward, (given a reward model) the mean return that model predicts for the same
    episodes, and the success rate where the env reports ``info["success"]`` (Meta-World: an
    episode succeeds if any step does), else None. ``policy`` None: uniformly random actions (the
    reference every run's return is read against). Episode ``i`` is reset with ``seed + i``, so
    every evaluation of a run plays the same starts."""
    env = envs.make(env_id)
    env.action_space.seed(seed)
    returns, predicted, successes = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, total, success = False, 0.0, None
        seen_obs, seen_act = [], []
        while not done:
            if policy is None:
                a = env.action_space.sample()
            else:
                with set_exploration_type(ExplorationType.DETERMINISTIC):
                    action, _ = act(policy, np.asarray(obs, np.float32).reshape(1, -1))
                a = action[0]
            seen_obs.append(np.asarray(obs, np.float32))
            seen_act.append(np.asarray(a, np.float32))
            if isinstance(env.action_space, gym.spaces.Box):
                a = np.clip(a, env.action_space.low, env.action_space.high)
            obs, reward, terminated, truncated, info = env.step(a)
            total += float(reward)
            if "success" in info:
                success = bool(success) or bool(info["success"])
            done = terminated or truncated
        returns.append(total)
        if success is not None:
            successes.append(success)
        if reward_model is not None:
            act_in = None if reward_model.state_only else np.stack(seen_act)
            with torch.no_grad():
                predicted.append(float(reward_model.predict(np.stack(seen_obs), act_in)[1].sum()))
    env.close()
    return (float(np.mean(returns)), float(np.mean(predicted)) if predicted else None,
            float(np.mean(successes)) if successes else None)


class Evaluator:
    def __init__(self, bus: Bus, cfg: EvaluatorConfig, episodes_seed_offset: int = 10_000):
        self.bus = bus
        self.cfg = cfg
        torch.set_num_threads(cfg.torch_threads)
        probe = envs.make(cfg.env)
        self.env_spec = V.EnvSpec.of_env(probe, cfg.env)
        probe.close()
        self.seed = episodes_seed_offset + cfg.seed  # the learner's in-loop evaluation used the same
        self.rewards: RewardModelSource | None = None
        if cfg.reward == "model":
            self.rewards = RewardModelSource(bus, self.env_spec)
        elif cfg.reward == "untrained":
            self.rewards = UntrainedReward(self.env_spec, cfg.seed)
        self._weights = bus.subscribe(
            bus.topics.policy_weights, S.PolicyWeights, capacity=4, ring=True,
            check=lambda msg, key: V.check_policy_spec(msg, key, self.env_spec))
        self._metrics = bus.publisher(bus.topics.metrics(bus.process_id))
        # the learner's current policy, for an evaluator that starts after it published (its
        # first policy, usually: the learner waits for the actors)
        self._asked = bus.query(bus.topics.policy_latest, S.PolicyWeights, timeout=3.0,
                                check=lambda msg, key: V.check_policy_spec(msg, key, self.env_spec))
        self.policy = None
        self.evaluations = 0
        self.next_eval = 0          # env steps at which the next evaluation is due
        self.random_return: float | None = None
        self.final_done = False
        self.last_steps = 0         # the learner's env steps in the newest policy seen

    def due(self, msg: S.PolicyWeights) -> bool:
        if msg.final:
            return True
        return self.evaluations == 0 or (self.cfg.eval_every_steps > 0 and msg.env_steps >= self.next_eval)

    def _newest(self, wait_s: float) -> S.PolicyWeights | None:
        got, self._asked = [*self._asked, *self._weights.drain()], []
        if not got:
            item = self._weights.get(timeout=wait_s)
            got = [item] if item is not None else []
        newest = None
        for item in got:  # a final policy is never skipped for a newer non-final one
            if newest is None or not newest.msg.final:
                newest = item
        return newest

    def step(self, wait_s: float = 0.5) -> bool:
        """Take the newest policy; evaluate it if due. True when an evaluation ran."""
        if self.rewards is not None:
            with self.bus.refusals.guard(self.bus.topics.reward_model):
                self.rewards.poll()
        item = self._newest(wait_s)
        if item is None:
            return False
        self.last_steps = int(item.msg.env_steps)
        if not self.due(item.msg):
            return False
        with self.bus.refusals.guard(item.key):
            try:
                self.policy, _ = from_message(item.msg, None)
            except ValueError as exc:
                raise V.Refused(item.key, "tensors", str(exc)) from None
            self.evaluate(item.msg)
            return True
        return False

    def evaluate(self, msg: S.PolicyWeights) -> dict[str, float]:
        started = time.monotonic()
        if self.random_return is None:
            self.random_return = evaluate(None, self.cfg.env, self.cfg.eval_episodes, self.seed)[0]
        model = self.rewards.model if self.rewards is not None else None
        true, predicted, success = evaluate(self.policy, self.cfg.env, self.cfg.eval_episodes,
                                            self.seed, reward_model=model)
        steps = int(msg.env_steps)
        values = {"eval_return": true, "eval_env_steps": steps, "eval_policy_version": int(msg.version),
                  "eval_random_return": self.random_return, "eval_seconds": time.monotonic() - started,
                  "evaluations": self.evaluations + 1}
        if success is not None:
            values["eval_success"] = success
        if predicted is not None:
            values["eval_predicted_return"] = predicted
            values["reward_model_version"] = model.version
        self.publish(steps, values)
        self.evaluations += 1
        if self.cfg.eval_every_steps > 0:
            self.next_eval = (steps // self.cfg.eval_every_steps + 1) * self.cfg.eval_every_steps
        self.final_done = bool(msg.final)
        log.info("policy v%d at %d env steps: eval return %.1f%s%s", msg.version, steps, true,
                 f" (r̂ v{model.version}: {predicted:.1f})" if predicted is not None else "",
                 " (final)" if msg.final else "")
        return values

    def publish(self, steps: int, values: dict[str, float]) -> None:
        m = S.Metrics(role="evaluator", step=steps)
        m.values.update(values)
        m.values.update(self.bus.refusals.as_metrics())
        self._metrics.put(m)

    def run(self, stop) -> None:
        last_report = time.monotonic()
        while not stop.is_set() and not self.final_done:
            self.step()
            if time.monotonic() - last_report >= self.cfg.metrics_interval_s:
                # between evaluations: what it has done and refused (the status shows it)
                self.publish(self.last_steps, {"evaluations": self.evaluations})
                last_report = time.monotonic()


def main(argv: list[str]) -> int:
    parser = role_parser("evaluator", __doc__)  # --set KEY=VALUE: a key of the learner section
    parser.add_argument("--env", help="gymnasium environment id (default: the learner section's)")
    parser.add_argument("--seed", type=int)
    args = parser.parse_args(argv)
    values = role_section(args, "learner")
    values.update({k: v for k, v in {"env": args.env, "seed": args.seed}.items() if v is not None})
    cfg = EvaluatorConfig.from_learner_section(values)
    stop = StopSignal()
    # announced once subscribed: the supervisor starts the learner only then (deploy/roles.py), so
    # a learner that finishes fast cannot put its final policy before the evaluator listens
    with Bus(bus_config_from_args(args), args.run, role="evaluator", process_id=args.id,
             announce=False) as bus:
        evaluator = Evaluator(bus, cfg)
        bus.announce()
        try:
            evaluator.run(stop)
        except BusClosed:
            pass
        print(f"evaluator done: {evaluator.evaluations} evaluations"
              + (", the final policy's included" if evaluator.final_done else ""), flush=True)
    return 0
