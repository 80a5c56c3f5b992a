"""Where the learner's rewards come from.

- ``env``: the environment's own reward (true-reward mode, the baseline for every preference run).
- ``model``: the newest reward model from the reward service (``reward/model``; a late learner asks
  ``reward/latest``), evaluated locally.
- ``untrained``: the zero-label control, a reward model as the service would build it (same
  members and sizes, seeded) that never sees a label; what a preference run is compared with to
  show what its labels bought.

A Preference Transformer (pbrl.nets.preference_transformer; offline refits) rewards a step given the
steps before it in its episode: :func:`label_with` then needs each transition's episode,
``episode`` and ``episode_step`` (:func:`add_episode_keys`), and runs every step's window.

A labeled transition also keeps the ensemble's std (``reward_std``), RUNE's exploration bonus. Each transition keeps the version that labeled it
  (``reward_version``; 0 = not labeled yet, reward 0) so that a newer model can relabel it:
  the whole replay buffer at once when the version arrives (``relabel: buffer``, PEBBLE) or each
  sampled batch lazily (``relabel: sample``).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch
from tensordict import TensorDict

from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.bus.session import Bus
from pbrl.nets.preference_transformer import PreferenceTransformerEnsemble, episode_key, episode_windows, window_rewards
from pbrl.nets.reward import RewardEnsemble
from pbrl.nets.reward_models import RewardModel

log = logging.getLogger(__name__)

RELABEL_BATCH = 8192


class RewardModelSource:
    """The newest reward model whose spec fits the run's env. Within one reward-service
    incarnation only a newer version replaces the model; a new incarnation's versions are taken
    as they come (so one absurd version number cannot shut out every later model). The model is
    kept on ``device`` (the learner's, so that relabeling its buffer stays there)."""

    def __init__(self, bus: Bus, env: V.EnvSpec | None = None, device: str | torch.device = "cpu"):
        self.bus = bus
        self.device = torch.device(device)
        self.model: RewardEnsemble | None = None
        self.incarnation: int | None = None   # of the reward service that sent the model
        self._local_version = 0                # counts every model taken, for relabeling
        check = lambda msg, key: V.check_reward_spec(msg, key, env)  # noqa: E731
        self._snapshots = bus.subscribe(bus.topics.reward_model, S.RewardModelSnapshot, capacity=2,
                                        ring=True, check=check)
        for reply in bus.query(bus.topics.reward_latest, S.RewardModelSnapshot, timeout=2.0, check=check):
            with bus.refusals.guard(reply.key):
                self._take(reply.msg)

    @property
    def version(self) -> int:
        """Increases with every model taken (transitions labeled by an older one are stale); the
        sender's own version number is ``model.version``."""
        return self._local_version

    def _take(self, msg: S.RewardModelSnapshot) -> bool:
        same_service = msg.header.incarnation == self.incarnation
        if self.model is not None and same_service and msg.version <= self.model.version:
            return False
        try:
            self.model = RewardEnsemble.from_snapshot(msg).to(self.device)
        except ValueError as exc:  # the spec passed its check, the tensors do not fit it
            raise V.Refused(self.bus.topics.reward_model, "tensors", str(exc)) from None
        self.incarnation = msg.header.incarnation
        self._local_version += 1
        log.info("reward model version %d (%d labels)", msg.version, msg.num_labels)
        return True

    def poll(self) -> bool:
        """Take the newest snapshot that arrived; True when the model changed."""
        changed = False
        for got in self._snapshots.drain():
            with self.bus.refusals.guard(got.key):
                changed |= self._take(got.msg)
        return changed

    def label(self, td: TensorDict) -> TensorDict:
        """Set next.reward, reward_std and reward_version of transitions [N] from the newest model."""
        if self.model is None:
            td["next", "reward"] = torch.zeros_like(td["next", "reward"])
            td["reward_std"] = torch.zeros_like(td["reward_std"])
            td["reward_version"] = torch.zeros_like(td["reward_version"])
            return td
        label_with(self.model, td)
        td["reward_version"] = torch.full_like(td["reward_version"], self.version)
        return td


class UntrainedReward(RewardModelSource):
    """The zero-label control's reward: one fixed, untrained ensemble (the reward service's default
    members and sizes, seeded by the run's seed), version 1 from the start; no bus."""

    def __init__(self, env: V.EnvSpec, seed: int, members: int = 3, hidden: tuple = (64, 64),
                 device: str | torch.device = "cpu"):
        # a discrete action is one input, as the reward service's pool stores it
        self.device = torch.device(device)
        self.model = RewardEnsemble(env.obs_dim, math.prod(env.act_shape), members, list(hidden),
                                    generator=torch.Generator().manual_seed(seed)).to(self.device)
        self.incarnation = None
        self._local_version = 1

    def poll(self) -> bool:
        return False


EPISODE_KEYS = ("episode", "episode_step")


def add_episode_keys(td: TensorDict, chunk: S.TrajectoryChunk) -> TensorDict:
    """Add ``episode`` (int64 [T], a key of the step's episode unique across the run:
    pbrl.nets.preference_transformer.episode_key) and ``episode_step`` (int64 [T]) to the transitions
    ``td`` made from ``chunk`` (learner.transitions.chunk_to_transitions)."""
    episode_ids = S.unpack(chunk.episode_id, "episode_id")
    td["episode"] = torch.from_numpy(episode_key(chunk.header.source_id, chunk.header.incarnation,
                                                 chunk.env_index, episode_ids))
    td["episode_step"] = torch.from_numpy(S.unpack(chunk.episode_step, "episode_step").astype(np.int64))
    return td


def label_with(model: RewardModel, td: TensorDict) -> TensorDict:
    """Set next.reward of transitions [N] to the model's reward (its normalised ensemble mean) and
    reward_std to the members' std (RUNE's bonus, before its β). A Preference Transformer rewards
    each step on the window of up to max_length steps of its episode that ends at it, found from
    the transitions' ``episode`` and ``episode_step`` (in any order; :func:`add_episode_keys`)."""
    if isinstance(model, PreferenceTransformerEnsemble):
        return _label_with_windows(model, td)
    means, stds = [], []
    for start in range(0, td.shape[0], RELABEL_BATCH):
        part = td[start:start + RELABEL_BATCH]
        _, mean, std = model.predict(part["observation"], None if model.state_only else part["action"])
        means.append(mean)
        stds.append(std)
    reward = td["next", "reward"]
    td["next", "reward"] = torch.cat(means).unsqueeze(-1).to(reward.device, reward.dtype)
    if "reward_std" in td.keys():
        td["reward_std"] = torch.cat(stds).to(td["reward_std"].device, td["reward_std"].dtype)
    return td


def _label_with_windows(model: PreferenceTransformerEnsemble, td: TensorDict) -> TensorDict:
    missing = [k for k in EPISODE_KEYS if k not in td.keys()]
    if missing:
        raise ValueError(f"transitions lack {', '.join(missing)}: a Preference Transformer rewards a step given "
                         "the steps before it in its episode, so relabeling needs each transition's episode "
                         "(learner.rewards.add_episode_keys on each chunk's transitions)")
    windows = episode_windows(td["episode"].cpu().numpy(), td["episode_step"].cpu().numpy(), model.max_length)
    inputs = model.inputs(td["observation"].cpu(), None if model.state_only else td["action"].cpu())
    members = window_rewards(model, inputs, windows)
    mean = members.mean(0)
    std = (members - mean).square().mean(0).sqrt()   # the population std, as RewardEnsemble.predict's
    reward = td["next", "reward"]
    td["next", "reward"] = mean.unsqueeze(-1).to(reward.device, reward.dtype)
    if "reward_std" in td.keys():
        td["reward_std"] = std.to(td["reward_std"].device, td["reward_std"].dtype)
    return td


def relabel_buffer(buffer, source: RewardModelSource) -> int:
    """Relabel every transition in a torchrl replay buffer with the newest model; returns how many."""
    n = len(buffer)
    for start in range(0, n, RELABEL_BATCH):
        view = buffer.storage.get(slice(start, min(n, start + RELABEL_BATCH)))  # a view: written in place
        labeled = source.label(view.select("observation", "action", "reward_version", "reward_std",
                                           ("next", "reward")).clone())
        view.set_(("next", "reward"), labeled["next", "reward"])
        view.set_("reward_std", labeled["reward_std"])
        view.set_("reward_version", labeled["reward_version"])
    return n


def relabel_stale(batch: TensorDict, source: RewardModelSource) -> TensorDict:
    """Lazy relabeling: recompute the rewards of sampled transitions labeled by an older model."""
    if source.model is None:
        return batch
    stale = batch["reward_version"] < source.version
    if bool(stale.any()):
        batch[stale] = source.label(batch[stale])
    return batch
