"""What PEBBLE's state-entropy reward costs beside the SAC update it feeds.

    python bench/state_entropy.py [--states 10000] [--batch 256] [--obs-dim 17] [--json PATH]

Times, on one torch thread, (a) one SAC update of pbrl's learner (256×256 nets, HalfCheetah sizes,
the batch given) and (b) the intrinsic reward of that batch: exact k-th neighbour (k = 5) distance
among ``--states`` buffer states (pbrl/nets/state_entropy.py: cdist in blocks, then top-k), plus the
draw of those states from the replay buffer. Goal: (b) below 20 % of (a).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from bench._common import machine, report  # noqa: E402
from learner.config import SACConfig  # noqa: E402
from learner.sac import SAC  # noqa: E402
from pbrl.nets.policy import PolicySpec  # noqa: E402


def timed(fn, repeats: int) -> float:
    fn()
    started = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - started) / repeats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--states", type=int, default=10_000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--obs-dim", type=int, default=17)
    p.add_argument("--act-dim", type=int, default=6)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--json")
    args = p.parse_args()
    torch.set_num_threads(1)
    spec = PolicySpec("sac", args.obs_dim, args.act_dim, False, [256, 256], [-1.0] * args.act_dim, [1.0] * args.act_dim)
    n = max(args.states, 20_000)
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.standard_normal((n, args.obs_dim), dtype=np.float32))
    data = TensorDict({
        "observation": obs, "action": torch.from_numpy(rng.uniform(-1, 1, (n, args.act_dim)).astype(np.float32)),
        "env_reward": torch.zeros(n), "reward_version": torch.zeros(n, dtype=torch.int64),
        "reward_std": torch.zeros(n), "policy_version": torch.zeros(n, dtype=torch.int64),
        "next": TensorDict({"observation": obs.roll(1, 0), "reward": torch.zeros(n, 1),
                            "done": torch.zeros(n, 1, dtype=torch.bool),
                            "terminated": torch.zeros(n, 1, dtype=torch.bool)}, [n]),
    }, [n])
    plain = SAC(spec, SACConfig(batch_size=args.batch, buffer_size=n), 0)
    plain.add(data)
    pre = SAC(spec, SACConfig(batch_size=args.batch, buffer_size=n, unsup_steps=10**9,
                              unsup_states=args.states), 0, reward_from_model=True)
    pre.add(data)
    update_s = timed(plain.update, args.repeats)
    pre_update_s = timed(pre.update, args.repeats)
    batch = pre.buffer.sample()
    reward_s = timed(lambda: pre._intrinsic_rewards(batch), args.repeats)
    report({
        "machine": machine(),
        "sizes": f"batch {args.batch}, {args.states:,} reference states, obs {args.obs_dim}, 1 thread",
        "sac_update_ms": round(update_s * 1e3, 2),
        "intrinsic_reward_ms": round(reward_s * 1e3, 2),
        "intrinsic_share_of_update": round(reward_s / update_s, 3),
        "pretraining_update_ms": round(pre_update_s * 1e3, 2),
        "pretraining_update_ratio": round(pre_update_s / update_s, 3),
    }, args.json)


if __name__ == "__main__":
    main()
