"""TrajectoryChunk (read by pbrl.bus.chunks) -> a TensorDict of transitions in torchrl's layout.

    observation [T, obs_dim]   action [T, act_dim] (int64 [T] for discrete actions)
    next: observation, reward [T, 1], done [T, 1], terminated [T, 1]
    env_reward [T]             the environment's own reward, kept for evaluation and relabeling
    reward_version [T]         reward-model version that produced next.reward (0: env reward)
    reward_std [T]             the reward ensemble's std at the step (0: env reward), RUNE's bonus
    policy_version [T]         version of the policy that acted (-1: random actions)
    action_log_prob [T]        behaviour log-probability (PPO chunks)
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from pbrl.bus import schema as S
from pbrl.bus.chunks import read_chunk


def chunk_to_transitions(chunk: S.TrajectoryChunk, topic: str = "") -> TensorDict:
    arrays = read_chunk(chunk, topic)
    arrays.check_steps("action", "terminated", "env_reward")
    steps = arrays.steps
    obs = arrays.obs.reshape(steps, -1).astype(np.float32)
    next_obs = arrays.next_observations().reshape(steps, -1).astype(np.float32)
    terminated = arrays.terminated.astype(bool)
    truncated = arrays.truncated.astype(bool)
    env_reward = arrays.env_reward.astype(np.float32)
    action = arrays.action
    action_t = torch.from_numpy(np.array(action, dtype=np.int64 if action.dtype.kind in "iu" else np.float32))
    td = TensorDict({
        "observation": torch.from_numpy(obs),
        "action": action_t,
        "env_reward": torch.from_numpy(env_reward),
        "reward_version": torch.zeros(steps, dtype=torch.int64),
        "reward_std": torch.zeros(steps, dtype=torch.float32),
        "policy_version": torch.from_numpy(arrays.policy_version.astype(np.int64)),
        "next": TensorDict({
            "observation": torch.from_numpy(next_obs),
            "reward": torch.from_numpy(env_reward).unsqueeze(-1),
            "done": torch.from_numpy(terminated | truncated).unsqueeze(-1),
            "terminated": torch.from_numpy(terminated).unsqueeze(-1),
        }, batch_size=[steps]),
    }, batch_size=[steps])
    if arrays.log_prob.size:
        td["action_log_prob"] = torch.from_numpy(arrays.log_prob.astype(np.float32))
    return td
