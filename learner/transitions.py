"""TrajectoryChunk -> a TensorDict of transitions in torchrl's layout.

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


def chunk_to_transitions(chunk: S.TrajectoryChunk, topic: str = "") -> TensorDict:
    obs = S.unpack(chunk.obs, "obs", topic)
    steps = obs.shape[0]
    obs = obs.reshape(steps, -1).astype(np.float32)
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    explicit = S.unpack(chunk.next_obs, "next_obs", topic).reshape(-1, obs.shape[1])
    at = S.unpack(chunk.next_obs_step, "next_obs_step", topic)
    if steps - 1 not in set(at.tolist()):
        raise S.MessageError(topic, "chunk lacks the next observation of its last step")
    next_obs[at] = explicit
    terminated = S.unpack(chunk.terminated, "terminated", topic).astype(bool)
    truncated = S.unpack(chunk.truncated, "truncated", topic).astype(bool)
    env_reward = S.unpack(chunk.env_reward, "env_reward", topic).astype(np.float32)
    action = S.unpack(chunk.action, "action", topic)
    for name, arr in (("action", action), ("terminated", terminated), ("env_reward", env_reward)):
        if arr.shape[0] != steps:
            raise S.MessageError(topic, f"{name} has {arr.shape[0]} steps, obs has {steps}")
    action_t = torch.from_numpy(np.array(action, dtype=np.int64 if action.dtype.kind in "iu" else np.float32))
    log_prob = S.unpack(chunk.log_prob, "log_prob", topic)
    td = TensorDict({
        "observation": torch.from_numpy(obs),
        "action": action_t,
        "env_reward": torch.from_numpy(env_reward),
        "reward_version": torch.zeros(steps, dtype=torch.int64),
        "reward_std": torch.zeros(steps, dtype=torch.float32),
        "policy_version": torch.from_numpy(S.unpack(chunk.policy_version, "policy_version", topic).astype(np.int64)),
        "next": TensorDict({
            "observation": torch.from_numpy(next_obs),
            "reward": torch.from_numpy(env_reward).unsqueeze(-1),
            "done": torch.from_numpy(terminated | truncated).unsqueeze(-1),
            "terminated": torch.from_numpy(terminated).unsqueeze(-1),
        }, batch_size=[steps]),
    }, batch_size=[steps])
    if log_prob.size:
        td["action_log_prob"] = torch.from_numpy(log_prob.astype(np.float32))
    return td
