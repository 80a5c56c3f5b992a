"""Wall time of a whole SAC run: `pbrl local --reward env` against CleanRL's
sac_continuous_action loop on the same env and steps, written here (bench/sac_update.py's
CleanRLSAC: CleanRL's update; this file adds its env loop: random actions for the first
``learning_starts`` steps, then one env step and one update per step).

    python bench/wall_time.py [--env Hopper-v5] [--steps 20000 100000] [--quick] [--json PATH]

Both take pbrl local's learning_starts for the size (min(5000, max(1000, steps / 10))), one torch
thread, batch 256, 256x256 nets. pbrl's figure is the whole command (start-up of every process,
the actor, the evaluator's evaluations beside training, the recorder writing the log, the orderly
stop); CleanRL's is its loop from the first env step to the last update, without evaluation.
Ratio pbrl / CleanRL; goal <= 1.0. Also pbrl's training span (first logged chunk to the final
policy, from the log) against CleanRL's loop: the cost without start-up and shutdown. Both final returns are printed (pbrl: its evaluator's last
evaluation; CleanRL: 5 deterministic episodes after training) as a check that both learned.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench._common import machine, report  # noqa: E402
from bench.sac_update import CleanRLSAC  # noqa: E402


def learning_starts(steps: int) -> int:
    return min(5000, max(1000, steps // 10))  # deploy/local.py's profile


def cleanrl_run(env_id: str, steps: int, seed: int = 0) -> tuple[float, float]:
    """(wall seconds of the training loop, mean return of 5 deterministic episodes after it)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    env = gym.make(env_id)
    low, high = env.action_space.low, env.action_space.high
    sac = CleanRLSAC(steps, torch.device("cpu"), env.observation_space.shape[0], env.action_space.shape[0],
                     low, high, random_fill=False)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    start = time.perf_counter()
    for step in range(steps):
        action = env.action_space.sample() if step < learning_starts(steps) else sac.act(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        sac.add(obs, next_obs, action, reward, terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
        if step >= learning_starts(steps):
            sac.update()
    wall = time.perf_counter() - start
    returns = []
    for i in range(5):
        obs, _ = env.reset(seed=10_000 + i)
        done, total = False, 0.0
        while not done:
            with torch.no_grad():
                x = torch.relu(sac.actor.fc2(torch.relu(sac.actor.fc1(torch.as_tensor(obs, dtype=torch.float32)))))
                a = torch.tanh(sac.actor.fc_mean(x)) * sac.actor.action_scale + sac.actor.action_bias
            obs, r, term, trunc, _ = env.step(a.numpy())
            total += float(r)
            done = term or trunc
        returns.append(total)
    return wall, float(np.mean(returns))


def training_span_s(run_dir: str) -> float:
    """Seconds from the first logged chunk to the learner's final policy: the run without its
    start-up and shutdown."""
    from pbrl.bus import topics as T
    from pbrl.log.reader import LogReader

    first = last = None
    with LogReader(os.path.join(run_dir, "log.mcap")) as log:
        for m in log.messages([T.TRAJ_ALL, T.POLICY_WEIGHTS]):
            if first is None and "/traj/" in m.topic:
                first = m.log_time_ns
            if m.topic.endswith("/policy/weights") and m.msg.final:
                last = m.log_time_ns
    return (last - first) / 1e9 if first is not None and last is not None else float("nan")


def pbrl_run(env_id: str, steps: int, runs_dir: str, seed: int = 0) -> tuple[float, float | None, str]:
    """(wall seconds of `pbrl local`, its final eval return, the run folder)."""
    run = f"wall-{env_id.lower().replace('-', '')}-{steps}-{os.getpid()}"
    cmd = [sys.executable, "-m", "pbrl.cli", "local", "--method", "sac", "--reward", "env", "--env", env_id,
           "--steps", str(steps), "--seed", str(seed), "--run", run, "--runs-dir", runs_dir]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"pbrl local failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    found = re.search(r"final eval return \(true reward\): (-?[\d,.]+)", done.stdout)
    return wall, float(found.group(1).replace(",", "")) if found else None, os.path.join(runs_dir, run)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, nargs="+", default=[20_000, 100_000])
    parser.add_argument("--quick", action="store_true", help="1,500 steps")
    parser.add_argument("--runs-dir", default=None, help="where pbrl local's run folders go (default: a temp dir)")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.quick:
        args.steps = [1500]
    runs_dir = args.runs_dir or tempfile.mkdtemp(prefix="pbrl-wall-")
    result: dict = {"env": args.env, "torch_threads": 1}
    for steps in args.steps:
        pbrl_wall, pbrl_return, run_dir = pbrl_run(args.env, steps, runs_dir)
        clean_wall, clean_return = cleanrl_run(args.env, steps)
        result[f"pbrl_local_wall_s_{steps}"] = round(pbrl_wall, 1)
        result[f"cleanrl_wall_s_{steps}"] = round(clean_wall, 1)
        result[f"wall_ratio_{steps}"] = round(pbrl_wall / clean_wall, 3)
        span = training_span_s(run_dir)
        result[f"pbrl_training_s_{steps}"] = round(span, 1)  # first chunk -> final policy
        result[f"training_ratio_{steps}"] = round(span / clean_wall, 3)
        result[f"pbrl_final_return_{steps}"] = pbrl_return
        result[f"cleanrl_final_return_{steps}"] = round(clean_return, 1)
        result[f"pbrl_run_dir_{steps}"] = run_dir
    result.update({"goal_ratio": 1.0, "machine": machine()})
    report(result, args.json)


if __name__ == "__main__":
    main()
