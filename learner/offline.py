"""Train a policy offline on a run's logged transitions: ``pbrl offline policy FILE --algo iql``.

The transitions come from the log's trajectory chunks (every actor, every policy version). Their
rewards are the reward ensemble refit from the logged labels (reward_service.offline.refit), or
the environment's reward with ``--reward env``. The policy trains with torchrl's IQLLoss (or
CQLLoss) for a number of gradient updates and is evaluated on the true reward, beside a random
policy on the same episodes. Both the refit and the policy's updates run on ``--device`` (default
auto: CUDA where torch sees it); the policy comes back to the CPU for its evaluation and ``--out``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import CQLLoss, IQLLoss, SoftUpdate

from learner.evaluator import evaluate
from learner.rewards import label_with
from learner.sac import build_qvalue
from learner.transitions import chunk_to_transitions
from pbrl import devices, envs
from pbrl.logfile import LogError, LogReader
from pbrl.policy_nets import build_policy, spec_for_env

log = logging.getLogger(__name__)


@dataclass
class OfflinePolicyConfig:
    algo: str = "iql"
    updates: int = 20_000
    batch_size: int = 256
    hidden: list = field(default_factory=lambda: [256, 256])
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    expectile: float = 0.7           # IQL (Kostrikov et al.: 0.7 for locomotion)
    temperature: float = 3.0         # IQL's advantage temperature (inverse beta)
    cql_alpha: float = 5.0           # CQL's conservative weight
    eval_episodes: int = 5
    seed: int = 0
    device: str = "auto"             # auto | cpu | cuda | cuda:N: where the updates run

    def __post_init__(self):
        if self.algo not in ("iql", "cql"):
            from pbrl.config import ConfigError

            raise ConfigError(f"offline policy algo {self.algo!r} must be iql or cql")
        devices.check(self.device, "offline policy device")


def logged_transitions(path: str) -> tuple[TensorDict, str]:
    """Every logged transition (torchrl layout) and the env id."""
    parts, env_id = [], ""
    with LogReader(path) as log:
        for m in log.messages(["traj/*"]):
            parts.append(chunk_to_transitions(m.msg, m.topic))
            env_id = env_id or m.msg.env_id
    if not parts:
        raise LogError(f"{path} has no trajectory chunks (traj/*) to train on")
    return torch.cat(parts), env_id


def _loss(cfg: OfflinePolicyConfig, spec, policy, device: torch.device):
    """The IQL (or CQL) loss of ``policy`` (already on ``device``), its critics built there too, so
    that the loss shares the policy's parameters."""
    qvalue = build_qvalue(spec, cfg.hidden).to(device)
    if cfg.algo == "iql":
        value = ValueOperator(MLP(in_features=spec.obs_dim, out_features=1, num_cells=cfg.hidden,
                                  activation_class=nn.ReLU), in_keys=["observation"]).to(device)
        loss = IQLLoss(policy, qvalue, value, num_qvalue_nets=2, loss_function="l2",
                       temperature=cfg.temperature, expectile=cfg.expectile, deactivate_vmap=True)
    else:
        loss = CQLLoss(policy, qvalue, loss_function="l2", alpha_init=1.0, with_lagrange=False,
                       min_q_weight=cfg.cql_alpha, deactivate_vmap=True)
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss.to(device)


def train(path: str, cfg: OfflinePolicyConfig, reward_model=None) -> dict:
    """Fit the policy on ``cfg.device``; returns its evaluation (true reward) beside a random
    policy's, and the policy (on the CPU)."""
    device = devices.resolve(cfg.device, "offline policy device")
    torch.manual_seed(cfg.seed)
    data, env_id = logged_transitions(path)
    if reward_model is not None:
        label_with(reward_model, data)
    env = envs.make(env_id)
    spec = spec_for_env(env, "sac", cfg.hidden)
    if spec.discrete:
        raise LogError(f"offline {cfg.algo} needs continuous actions; {env_id} has discrete ones")
    low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
    margin = 1e-4 * (high - low)   # a TanhNormal's log-prob is -inf exactly at the bounds
    data["action"] = data["action"].clamp(torch.as_tensor(low + margin, dtype=torch.float32),
                                          torch.as_tensor(high - margin, dtype=torch.float32))
    policy = build_policy(spec).to(device)
    loss = _loss(cfg, spec, policy, device)
    target = SoftUpdate(loss, tau=cfg.tau)
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    buffer = ReplayBuffer(storage=LazyTensorStorage(data.shape[0], device=device), batch_size=cfg.batch_size,
                          generator=torch.Generator().manual_seed(cfg.seed))
    buffer.extend(data.select("observation", "action", ("next", "observation"), ("next", "reward"),
                              ("next", "done"), ("next", "terminated")))
    started = time.monotonic()
    for i in range(cfg.updates):
        out = loss(buffer.sample())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        target.step()
        if (i + 1) % 2000 == 0:
            log.info("%s update %d/%d: %s", cfg.algo, i + 1, cfg.updates,
                     ", ".join(f"{k} {v.item():.3f}" for k, v in out.items() if k.startswith("loss_")))
    seconds = time.monotonic() - started
    policy = policy.to("cpu")   # evaluation and PolicyWeights take a CPU policy
    returned, _, _ = evaluate(policy, env_id, cfg.eval_episodes, seed=20_000 + cfg.seed)
    return {"env": env_id, "transitions": int(data.shape[0]), "updates": cfg.updates,
            "train_seconds": round(seconds, 1), "eval_return": returned,
            "random_return": evaluate(None, env_id, cfg.eval_episodes, 20_000 + cfg.seed)[0],
            "policy": policy, "spec": spec}


def main(argv: list[str] | None = None) -> int:
    import argparse

    from pbrl.config import from_dict, parse_overrides
    from pbrl.policy_nets import to_message
    from pbrl.schema import encode

    p = argparse.ArgumentParser(prog="pbrl offline policy", description=__doc__)
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--algo", choices=("iql", "cql"))
    p.add_argument("--updates", type=int, help="gradient updates (default 20000)")
    p.add_argument("--reward", choices=("model", "env"), default="model",
                   help="model: relabel with the reward model refit from the log (default); env: the env reward")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key: hidden, batch_size, lr, expectile, temperature, cql_alpha, ...")
    p.add_argument("--out", help="write the policy (PolicyWeights) to this file")
    p.add_argument("--device", help="auto (default: CUDA if torch sees one), cpu, cuda or cuda:N: "
                                    "where the reward refit and the policy's updates run")
    args = p.parse_args(argv)
    values = parse_overrides(args.set)
    values.update({k: v for k, v in (("algo", args.algo), ("updates", args.updates), ("device", args.device))
                   if v is not None})
    cfg = from_dict(OfflinePolicyConfig, values, "offline policy")
    devices.resolve(cfg.device, "--device")   # refused before the log is read
    model = None
    if args.reward == "model":
        from reward_service.offline import refit, service_config

        fitted = refit(args.file, service_config(args.file, {}, cfg.device))
        print("\n".join(fitted.lines()))
        model = fitted.model
    result = train(args.file, cfg, model)
    print(f"{cfg.algo} on {result['transitions']:,} logged transitions of {result['env']} "
          f"({'refit reward model' if model else 'env reward'}), {cfg.updates:,} updates in "
          f"{result['train_seconds']} s: eval return {result['eval_return']:.1f} "
          f"(random policy {result['random_return']:.1f})")
    if args.out:
        with open(args.out, "wb") as f:
            f.write(encode(to_message(result["policy"], result["spec"], 1)))
        print(f"policy written to {args.out}")
    return 0
