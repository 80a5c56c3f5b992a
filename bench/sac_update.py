"""SAC gradient updates/s: pbrl's learner against a CleanRL-style update loop written here.

    python bench/sac_update.py [--threads 1 2] [--seconds 20] [--process-seconds 40] [--quick]
                               [--compile] [--device cpu] [--json PATH]

Three figures per torch thread count, all in one run, same sizes (HalfCheetah-v5: 17 obs, 6
actions; 256x256 actor and twin critics; batch 256; autotuned alpha):

1. ``cleanrl``: the update of CleanRL's sac_continuous_action.py in plain torch, written in this
   file (separate actor, two critic modules and two target modules; the critics every step, the
   actor and alpha twice every second step; a Python loop over the parameters for the soft target
   update), on a buffer of random transitions.
2. ``pbrl_update``: learner.sac.SAC.update on a filled buffer in this process, the loop the
   learner runs, sampling included (metrics read every 100 updates, as the learner reads them).
3. ``pbrl_learner_process``: the learner process itself, fed by two actor processes through a
   router, UTD 1: its ``updates_per_s`` metric (``--process-seconds 0`` skips it). On a 2-core
   machine the actors share the cores with it, which the in-process figures do not.

Ratios: pbrl / cleanrl at the same threads. Goal: >= 1.3x on the same CPU threads.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

from bench._common import Cluster, machine, report  # noqa: E402

OBS, ACT, HIDDEN, BATCH = 17, 6, 256, 256


# -- CleanRL's sac_continuous_action.py update, in plain torch -------------------------------------

class _SoftQ(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim + act_dim, HIDDEN)
        self.fc2 = nn.Linear(HIDDEN, HIDDEN)
        self.fc3 = nn.Linear(HIDDEN, 1)

    def forward(self, x, a):
        x = F.relu(self.fc1(torch.cat([x, a], 1)))
        return self.fc3(F.relu(self.fc2(x)))


class _Actor(nn.Module):
    LOG_STD_MAX, LOG_STD_MIN = 2, -5

    def __init__(self, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, HIDDEN)
        self.fc2 = nn.Linear(HIDDEN, HIDDEN)
        self.fc_mean = nn.Linear(HIDDEN, act_dim)
        self.fc_logstd = nn.Linear(HIDDEN, act_dim)
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def get_action(self, x):
        x = F.relu(self.fc2(F.relu(self.fc1(x))))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = self.LOG_STD_MIN + 0.5 * (self.LOG_STD_MAX - self.LOG_STD_MIN) * (log_std + 1)
        normal = torch.distributions.Normal(mean, log_std.exp())
        x_t = normal.rsample()
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        log_prob = normal.log_prob(x_t) - torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6)
        return action, log_prob.sum(1, keepdim=True)


class CleanRLSAC:
    """The learning part of CleanRL's loop (defaults: gamma 0.99, tau 0.005, q_lr 1e-3,
    policy_lr 3e-4, policy_frequency 2, target_network_frequency 1, autotune), on a buffer of
    ``buffer_size`` transitions: random ones (``random_fill``) or those ``add`` puts in."""

    def __init__(self, buffer_size: int, device: torch.device, obs_dim: int = OBS, act_dim: int = ACT,
                 low: np.ndarray | None = None, high: np.ndarray | None = None, random_fill: bool = True):
        low = -np.ones(act_dim) if low is None else low
        high = np.ones(act_dim) if high is None else high
        self.device = device
        self.actor = _Actor(obs_dim, act_dim, low, high).to(device)
        self.qf1, self.qf2 = _SoftQ(obs_dim, act_dim).to(device), _SoftQ(obs_dim, act_dim).to(device)
        self.qf1_target, self.qf2_target = _SoftQ(obs_dim, act_dim).to(device), _SoftQ(obs_dim, act_dim).to(device)
        self.qf1_target.load_state_dict(self.qf1.state_dict())
        self.qf2_target.load_state_dict(self.qf2.state_dict())
        self.q_optimizer = torch.optim.Adam(list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=1e-3)
        self.actor_optimizer = torch.optim.Adam(list(self.actor.parameters()), lr=3e-4)
        self.target_entropy = -float(act_dim)
        self.log_alpha = torch.zeros(1, requires_grad=True, device=device)
        self.alpha = self.log_alpha.exp().item()
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=1e-3)
        g = torch.Generator().manual_seed(0)
        self.obs = torch.randn(buffer_size, obs_dim, generator=g).to(device)
        self.next_obs = torch.randn(buffer_size, obs_dim, generator=g).to(device)
        self.actions = (torch.rand(buffer_size, act_dim, generator=g) * 2 - 1).to(device)
        self.rewards = torch.randn(buffer_size, generator=g).to(device)
        self.dones = torch.zeros(buffer_size, device=device)
        self.size = buffer_size if random_fill else 0
        self.pos = 0
        self.step = 0

    def add(self, obs, next_obs, action, reward: float, terminated: bool) -> None:
        i = self.pos
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.actions[i] = torch.as_tensor(action, dtype=torch.float32)
        self.rewards[i] = float(reward)
        self.dones[i] = float(terminated)
        self.pos = (i + 1) % self.obs.shape[0]
        self.size = min(self.size + 1, self.obs.shape[0])

    def act(self, obs) -> np.ndarray:
        with torch.no_grad():
            action, _ = self.actor.get_action(torch.as_tensor(obs, dtype=torch.float32, device=self.device)[None])
        return action[0].cpu().numpy()

    def update(self) -> None:
        idx = torch.randint(self.size, (BATCH,), device=self.device)
        obs, next_obs, actions = self.obs[idx], self.next_obs[idx], self.actions[idx]
        rewards, dones = self.rewards[idx], self.dones[idx]
        with torch.no_grad():
            next_actions, next_log_pi = self.actor.get_action(next_obs)
            qf1_next = self.qf1_target(next_obs, next_actions)
            qf2_next = self.qf2_target(next_obs, next_actions)
            min_qf_next = torch.min(qf1_next, qf2_next) - self.alpha * next_log_pi
            next_q = rewards.flatten() + (1 - dones.flatten()) * 0.99 * min_qf_next.view(-1)
        qf1_a = self.qf1(obs, actions).view(-1)
        qf2_a = self.qf2(obs, actions).view(-1)
        qf_loss = F.mse_loss(qf1_a, next_q) + F.mse_loss(qf2_a, next_q)
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.q_optimizer.step()
        if self.step % 2 == 0:
            for _ in range(2):
                pi, log_pi = self.actor.get_action(obs)
                min_qf_pi = torch.min(self.qf1(obs, pi), self.qf2(obs, pi))
                actor_loss = ((self.alpha * log_pi) - min_qf_pi).mean()
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                self.actor_optimizer.step()
                with torch.no_grad():
                    _, log_pi = self.actor.get_action(obs)
                alpha_loss = (-self.log_alpha.exp() * (log_pi + self.target_entropy)).mean()
                self.a_optimizer.zero_grad()
                alpha_loss.backward()
                self.a_optimizer.step()
                self.alpha = self.log_alpha.exp().item()
        for net, target in ((self.qf1, self.qf1_target), (self.qf2, self.qf2_target)):
            for param, target_param in zip(net.parameters(), target.parameters()):
                target_param.data.copy_(0.005 * param.data + (1 - 0.005) * target_param.data)
        self.step += 1


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def cleanrl_loop(device: torch.device):
    sac = CleanRLSAC(20_000, device)
    for _ in range(10):
        sac.update()
    return sac.update


# -- pbrl's update ---------------------------------------------------------------------------------

def pbrl_loop(device: str, compile_: bool):
    import gymnasium as gym

    from learner.config import SACConfig
    from learner.sac import SAC
    from learner.transitions import chunk_to_transitions
    from pbrl.bus.loadgen import make_chunk
    from pbrl.nets.policy import spec_for_env

    env = gym.make("HalfCheetah-v5")
    sac = SAC(spec_for_env(env, "sac", [HIDDEN, HIDDEN]),
              SACConfig(buffer_size=20_000, batch_size=BATCH, compile=compile_), 0, device=device)
    rng = np.random.default_rng(0)
    for i in range(40):
        sac.add(chunk_to_transitions(make_chunk(64, rng, episode=i)))
    for _ in range(20):  # warm-up, and compilation where asked for
        sac.update()

    def step():
        losses = sac.update()
        if sac.updates % 100 == 0:  # the learner reads its losses when it reports, not per update
            {k: float(v) for k, v in losses.items()}
    return step


def flops_per_update(step, updates: int = 2) -> float:
    """Floating-point operations of one update as torch's FlopCounterMode counts them (matmuls:
    2 per multiply-add), averaged over ``updates`` (CleanRL's actor steps every second update)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        for _ in range(updates):
            step()
    return counter.get_total_flops() / updates


def interleaved_rates(loops: dict, seconds: float, rounds: int, device: torch.device) -> dict[str, float]:
    """Updates/s of each loop, measured in ``rounds`` alternating slices of ``seconds / rounds``
    each (a neighbour's load on a shared machine then falls on all of them alike)."""
    done = {name: 0 for name in loops}
    spent = {name: 0.0 for name in loops}
    for _ in range(rounds):
        for name, step in loops.items():
            _sync(device)
            start = time.perf_counter()
            while time.perf_counter() - start < seconds / rounds:
                step()
                done[name] += 1
            _sync(device)
            spent[name] += time.perf_counter() - start
    return {name: done[name] / spent[name] for name in loops}


def learner_process_rate(seconds: float, threads: int, compile_: bool, logs: str) -> float:
    from pbrl.bus import schema as S
    from pbrl.bus.session import Bus
    from pbrl.config import BusConfig

    run = f"su{os.getpid()}{threads}"
    args = ["learner", "--run", run, "--algo", "sac", "--env", "HalfCheetah-v5",
            "--set", "metrics_interval_s=2", "--set", "eval_every_steps=0",
            "--set", f"torch_threads={threads}", "--set", "sac.learning_starts=2000",
            "--set", f"sac.compile={str(compile_).lower()}"]
    with Cluster(logs) as cluster, Bus(BusConfig(connect=[cluster.endpoint]), run, "bench", "bench") as bus:
        metrics = bus.subscribe(bus.topics.metrics("learner"), S.Metrics, capacity=1024)
        cluster.start("learner", *args)
        for i in range(2):
            cluster.start(f"actor-{i}", "actor", "--run", run, "--id", f"actor-{i}", "--env",
                          "HalfCheetah-v5", "--seed-steps", "0")
        rates, deadline, warm = [], time.monotonic() + seconds + 40, None
        while time.monotonic() < deadline:
            got = metrics.get(timeout=0.5)
            if got is None or "updates_per_s" not in got.msg.values:
                continue
            ups = got.msg.values["updates_per_s"]
            if ups > 0 and warm is None:
                warm = time.monotonic()  # the first window with updates is part warm-up
                continue
            if warm is not None:
                rates.append(ups)
                if time.monotonic() - warm >= seconds:
                    break
        return float(np.median(rates)) if rates else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seconds", type=float, default=20, help="per loop and thread count")
    parser.add_argument("--process-seconds", type=float, default=40)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--compile", action="store_true", help="pbrl's update with sac.compile: true")
    parser.add_argument("--quick", action="store_true", help="1 thread, 3 s each, no learner process")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.quick:
        args.threads, args.seconds, args.process_seconds = [1], 3.0, 0.0
    from pbrl.devices import resolve

    device = resolve(args.device)
    logs = tempfile.mkdtemp(prefix="pbrl-sac-update-")
    result: dict = {"device": str(device) if device.type == "cpu" else
                    f"{device} ({torch.cuda.get_device_name(device)})",
                    "compile": args.compile, "batch": BATCH, "hidden": [HIDDEN, HIDDEN]}
    for threads in args.threads:
        torch.set_num_threads(threads)
        loops = {"cleanrl": cleanrl_loop(device), "pbrl": pbrl_loop(str(device), args.compile)}
        if "cleanrl_gflop_per_update" not in result and not args.compile:
            for name, step in loops.items():
                result[f"{name}_gflop_per_update"] = round(flops_per_update(step) / 1e9, 3)
        rates = interleaved_rates(loops, args.seconds, rounds=3 if args.quick else 10, device=device)
        clean, ours = rates["cleanrl"], rates["pbrl"]
        result[f"cleanrl_updates_per_s_{threads}t"] = round(clean, 1)
        result[f"pbrl_update_per_s_{threads}t"] = round(ours, 1)
        result[f"pbrl_update_ratio_{threads}t"] = round(ours / clean, 3)
        if args.process_seconds and device.type == "cpu":
            proc = learner_process_rate(args.process_seconds, threads, args.compile, logs)
            result[f"pbrl_learner_process_per_s_{threads}t"] = round(proc, 1)
            result[f"pbrl_learner_process_ratio_{threads}t"] = round(proc / clean, 3)
    result.update({"goal_ratio": 1.3, "machine": machine(), "logs": logs})
    report(result, args.json)


if __name__ == "__main__":
    main()
