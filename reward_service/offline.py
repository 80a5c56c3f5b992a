"""Refit the reward ensemble from a run's log: ``pbrl offline reward FILE``.

The log holds every issued query (``queries/issued``, both segments), every label (``labels/*``)
and the service's acks (``acks/*``); a label counts when it was accepted. With a scripted teacher
(``--teacher mistake --eps 0.1``) the labeler answers every logged query first
(labeler.offline.relabel_log) and the fit takes its answers: a what-if on label noise without
rerunning the environment. The fit uses the run's own
``reward_service`` settings (from the log's config) unless --set overrides them, and the same
held-out split by query id, so the online model's last version is scored on the same held-out
labels for comparison; as the held-out set of a small run is small, both models are also scored on
2,000 random pairs of logged segments judged by the env reward. The correlation of r̂ with the env
reward is taken over logged steps.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from pbrl.config import from_dict, merge, parse_overrides
from pbrl.logfile import LogError, LogReader
from pbrl.reward_nets import RewardEnsemble
from pbrl.schema import PreferenceQuery, encode, label_value, unpack
from reward_service.config import RewardServiceConfig
from reward_service.training import (
    LabelSet,
    agreement,
    fit,
    preference_logits,
    segment_inputs,
    set_output_normaliser,
)


@dataclass
class LoggedLabels:
    queries: dict[str, PreferenceQuery] = field(default_factory=dict)   # issued, by id, in order
    choices: dict[str, int] = field(default_factory=dict)               # accepted label per query id
    label_msgs: dict = field(default_factory=dict)                      # the accepted Label messages
    online: RewardEnsemble | None = None                                 # the last model version
    config: dict = field(default_factory=dict)


def read_labels(path: str) -> LoggedLabels:
    out = LoggedLabels()
    sent: dict = {}
    accepted: set[str] = set()
    with LogReader(path) as log:
        out.config = log.summary().config or {}
        for m in log.messages(["queries/issued", "labels/*", "acks/*", "reward/model"]):
            msg = m.msg
            kind = m.topic.split("/")[2]
            if kind == "queries":
                out.queries[msg.query_id] = msg
            elif kind == "labels":
                sent.setdefault(msg.query_id, msg)   # the first: the service accepts a query's label once
            elif kind == "acks" and msg.accepted:
                accepted.add(msg.query_id)
            elif kind == "reward":
                out.online = RewardEnsemble.from_snapshot(msg)
    for qid in out.queries:
        if qid in accepted and qid in sent:
            out.label_msgs[qid] = sent[qid]
            out.choices[qid] = sent[qid].choice
    if not out.queries:
        raise LogError(f"{path} has no queries/issued messages: it is not a preference run's log "
                       "(or it was recorded before queries were logged)")
    return out


def logged_steps(path: str, limit: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``limit`` logged steps sampled uniformly: obs [S, ...], action [S, ...], env reward [S]."""
    obs, act, rew = [], [], []
    with LogReader(path) as log:
        for m in log.messages(["traj/*"]):
            obs.append(unpack(m.msg.obs, "obs"))
            act.append(unpack(m.msg.action, "action"))
            rew.append(unpack(m.msg.env_reward, "env_reward"))
    if not obs:
        raise LogError(f"{path} has no trajectory chunks (traj/*)")
    o, a, r = np.concatenate(obs), np.concatenate(act), np.concatenate(rew).astype(np.float64)
    if len(r) > limit:
        idx = np.sort(rng.choice(len(r), limit, replace=False))
        o, a, r = o[idx], a[idx], r[idx]
    return o, a, r


JUDGED_PAIRS = 2000


def judged_accuracy(model: RewardEnsemble | None, segments: tuple[np.ndarray, np.ndarray, np.ndarray],
                    pairs: tuple[np.ndarray, np.ndarray]) -> float:
    """How often the model orders random pairs of logged segments as their env-reward returns do
    (ties left out): a large, label-free test set, the same for every model scored."""
    if model is None:
        return math.nan
    obs, act, returns = segments
    x = torch.from_numpy(segment_inputs(obs, act, model.state_only))
    with torch.no_grad():
        predicted = model.segment_returns(x).mean(0).numpy()
    i, j = pairs
    decided = returns[i] != returns[j]
    return float(((predicted[i] > predicted[j]) == (returns[i] > returns[j]))[decided].mean())


def logged_segments(queries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """obs [S, H, ...], action [S, H, ...], env-reward return [S] of every queried segment."""
    obs, act, ret = [], [], []
    for q in queries:
        for seg in (q.left, q.right):
            obs.append(unpack(seg.obs, "obs"))
            act.append(unpack(seg.action, "action"))
            ret.append(float(unpack(seg.env_reward, "env_reward").sum()))
    return np.stack(obs), np.stack(act), np.asarray(ret)


@dataclass
class OfflineReward:
    model: RewardEnsemble
    labels: int                      # trainable labels fitted (held-out ones included)
    heldout: int
    heldout_accuracy: float          # the refit model on the held-out labels
    online_heldout_accuracy: float   # the run's last model version on the same labels
    env_agreement: float             # Pearson r of r̂ with the env reward over logged steps
    online_env_agreement: float
    judged_accuracy: float           # on JUDGED_PAIRS random pairs of logged segments (env reward judges)
    online_judged_accuracy: float
    relabeled: int = 0               # queries a teacher answered (with --teacher)
    changed: int = 0                 # ... whose answer differs from the logged one

    def lines(self) -> list[str]:
        out = [f"labels: {self.labels} ({self.heldout} held out)",
               f"held-out preference accuracy (on the logged answers): refit {self.heldout_accuracy:.3f}, "
               f"online model {self.online_heldout_accuracy:.3f}",
               f"preference accuracy on {JUDGED_PAIRS:,} random pairs of logged segments, judged by "
               f"the env reward: refit {self.judged_accuracy:.3f}, online model {self.online_judged_accuracy:.3f}",
               f"r̂ agreement with the env reward (Pearson r): refit {self.env_agreement:.3f}, "
               f"online model {self.online_env_agreement:.3f}"]
        if self.relabeled:
            out.insert(0, f"relabeled {self.relabeled} queries: {self.changed} answers changed "
                          f"({self.changed / self.relabeled:.1%})")
        return out


def _accuracy(model: RewardEnsemble | None, left, right, y) -> float:
    decided = y != 0.5
    if model is None or not decided.any():
        return math.nan
    with torch.no_grad():
        logits = preference_logits(model, torch.from_numpy(left[decided]), torch.from_numpy(right[decided]))
    return float(((logits.mean(0) > 0).numpy() == (y[decided] > 0.5)).mean())


def refit(path: str, cfg: RewardServiceConfig, relabeled: dict[str, int] | None = None) -> OfflineReward:
    """Fit the ensemble on the log's accepted labels, or on ``relabeled`` (query id -> Choice, a
    teacher's answers to the logged queries) where given."""
    logged = read_labels(path)
    rng = np.random.default_rng(cfg.seed)
    choices = dict(logged.choices)
    changed = 0
    for qid, choice in (relabeled or {}).items():
        changed += qid in logged.choices and choice != logged.choices[qid]
        choices[qid] = choice

    def label_set(answers: dict[str, int]) -> LabelSet:
        out = LabelSet(cfg.state_only, cfg.heldout_fraction)
        for qid, query in logged.queries.items():
            value = label_value(answers[qid]) if qid in answers else None
            if value is not None:
                out.add(query, value)
        return out

    labels = label_set(choices)
    if len(labels) < 2:
        raise LogError(f"{path}: {len(labels)} trainable labels; a fit needs at least 2")
    data = labels.pair_data(cfg.max_labels)
    seg = next(iter(logged.queries.values())).left
    obs_dim = int(np.prod(unpack(seg.obs).shape[1:]))
    act_dim = int(np.prod(unpack(seg.action).shape[1:]))
    template = RewardEnsemble(obs_dim, act_dim, cfg.ensemble_size, cfg.hidden_sizes, cfg.state_only,
                              generator=torch.Generator().manual_seed(cfg.seed))
    template.set_input_normaliser(np.concatenate([data.left, data.right]).reshape(-1, template.input_dim))
    result = fit(template, data, cfg, rng)
    obs, act, env_reward = logged_steps(path, cfg.norm_samples, rng)
    inputs = result.model.inputs(obs, None if cfg.state_only else act)
    set_output_normaliser(result.model, inputs)

    def env_corr(model: RewardEnsemble | None) -> float:
        if model is None:
            return math.nan
        with torch.no_grad():
            predicted = model.predict(obs, None if model.state_only else act)[1].numpy()
        return agreement(predicted, env_reward)

    # held-out accuracy is against the logged answers, also when a teacher relabeled the training set
    truth = data if relabeled is None else label_set(logged.choices).pair_data(cfg.max_labels)
    held = truth.heldout
    left, right, y = truth.left[held], truth.right[held], truth.y[held]
    segments = logged_segments(logged.queries.values())
    pairs = (rng.integers(len(segments[2]), size=JUDGED_PAIRS), rng.integers(len(segments[2]), size=JUDGED_PAIRS))
    return OfflineReward(
        model=result.model, labels=len(data), heldout=int(held.sum()),
        heldout_accuracy=_accuracy(result.model, left, right, y),
        online_heldout_accuracy=_accuracy(logged.online, left, right, y),
        env_agreement=env_corr(result.model), online_env_agreement=env_corr(logged.online),
        judged_accuracy=judged_accuracy(result.model, segments, pairs),
        online_judged_accuracy=judged_accuracy(logged.online, segments, pairs),
        relabeled=len(relabeled or {}), changed=changed)


def service_config(path: str, overrides: dict) -> RewardServiceConfig:
    """The run's reward_service section (from its log's config) with --set overrides."""
    with LogReader(path) as log:
        log_config = log.summary().config or {}
    return from_dict(RewardServiceConfig, merge(log_config.get("reward_service") or {}, overrides),
                     "reward_service")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl offline reward",
                                description="Refit the reward ensemble from the logged labels.")
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--teacher", help="relabel every logged query with this scripted teacher first")
    p.add_argument("--eps", type=float, help="the mistake teacher's error rate (labeler epsilon)")
    p.add_argument("--seed", type=int, default=0, help="the teacher's seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a reward_service key of the run's config, e.g. epochs=100")
    p.add_argument("--out", help="write the refit model (RewardModelSnapshot) to this file")
    args = p.parse_args(argv)
    cfg = service_config(args.file, parse_overrides(args.set))
    relabeled = None
    if args.teacher:
        from labeler.config import LabelerConfig
        from labeler.offline import relabel_log

        values = {"teacher": args.teacher, "seed": args.seed}
        if args.eps is not None:
            values["epsilon"] = args.eps
        relabeled = relabel_log(args.file, from_dict(LabelerConfig, values, "labeler"))
    result = refit(args.file, cfg, relabeled)
    print("\n".join(result.lines()))
    if args.out:
        with open(args.out, "wb") as f:
            f.write(encode(result.model.to_snapshot()))
        print(f"refit model written to {args.out}")
    return 0
