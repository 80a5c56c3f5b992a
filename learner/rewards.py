"""Where the learner's rewards come from.

- ``env``: the environment's own reward (true-reward mode, the baseline for every preference run).
- ``model``: the newest reward model from the reward service (``reward/model``; a late learner asks
  ``reward/latest``), evaluated locally. Each transition keeps the version that labeled it
  (``reward_version``; 0 = not labeled yet, reward 0) so that a newer model can relabel it:
  the whole replay buffer at once when the version arrives (``relabel: buffer``, PEBBLE) or each
  sampled batch lazily (``relabel: sample``).
"""

from __future__ import annotations

import logging

import torch
from tensordict import TensorDict

from pbrl import schema as S
from pbrl.bus import Bus
from pbrl.reward_nets import RewardEnsemble

log = logging.getLogger(__name__)

RELABEL_BATCH = 8192


class RewardModelSource:
    def __init__(self, bus: Bus):
        self.model: RewardEnsemble | None = None
        self._snapshots = bus.subscribe(bus.topics.reward_model, S.RewardModelSnapshot, capacity=2, ring=True)
        for reply in bus.query(bus.topics.reward_latest, S.RewardModelSnapshot, timeout=2.0):
            self._take(reply.msg)

    @property
    def version(self) -> int:
        return self.model.version if self.model is not None else 0

    def _take(self, msg: S.RewardModelSnapshot) -> bool:
        if msg.version <= self.version:
            return False
        try:
            self.model = RewardEnsemble.from_snapshot(msg)
        except ValueError as exc:
            log.warning("ignoring reward model: %s", exc)
            return False
        log.info("reward model version %d (%d labels)", msg.version, msg.num_labels)
        return True

    def poll(self) -> bool:
        """Take the newest snapshot that arrived; True when the version changed."""
        changed = False
        for got in self._snapshots.drain():
            changed |= self._take(got.msg)
        return changed

    def label(self, td: TensorDict) -> TensorDict:
        """Set next.reward and reward_version of transitions [N] from the newest model."""
        if self.model is None:
            td["next", "reward"] = torch.zeros_like(td["next", "reward"])
            td["reward_version"] = torch.zeros_like(td["reward_version"])
            return td
        rewards = []
        for start in range(0, td.shape[0], RELABEL_BATCH):
            part = td[start:start + RELABEL_BATCH]
            act = None if self.model.state_only else part["action"]
            rewards.append(self.model.predict(part["observation"], act)[1])
        td["next", "reward"] = torch.cat(rewards).unsqueeze(-1).to(td["next", "reward"].dtype)
        td["reward_version"] = torch.full_like(td["reward_version"], self.model.version)
        return td


def relabel_buffer(buffer, source: RewardModelSource) -> int:
    """Relabel every transition in a torchrl replay buffer with the newest model; returns how many."""
    n = len(buffer)
    for start in range(0, n, RELABEL_BATCH):
        view = buffer.storage.get(slice(start, min(n, start + RELABEL_BATCH)))  # a view: written in place
        labeled = source.label(view.select("observation", "action", "reward_version", ("next", "reward")).clone())
        view.set_(("next", "reward"), labeled["next", "reward"])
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
