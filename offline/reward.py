"""Refit the reward ensemble from a run's log: ``pbrl offline reward FILE``.

The log holds every issued query (``queries/issued``, both segments), every label (``labels/*``)
and the service's acks (``acks/*``); a label counts when it was accepted. With a scripted teacher
(``--teacher mistake --eps 0.1``) the labeler answers every logged query first
(offline.label.relabel_log) and the fit takes its answers: a what-if on label noise without
rerunning the environment. The fit uses the run's own
``reward_service`` settings (from the log's config) unless --set overrides them, and the same
held-out split by query id, so the online model's last version is scored on the same held-out
labels for comparison. As the held-out set of a small run is small, both models are also scored on
a test set judged by the env reward: the logged chunks are cut into segments as the service's pool
cuts them (:class:`~reward_service.pool.SegmentPool`, the run's segment_length and short_tail),
every segment that shares a step with a queried one (any issued query, answered or not) is left
out, and up to 2,000 distinct random pairs of the rest are judged (``--test-pairs`` asks for a
number, refused when the log cannot supply it). The correlation of r̂ with the env reward is taken
over logged steps (queried ones included). The fit runs on ``--device`` (default auto: CUDA where
torch sees it), never on the device the run's config named for its online service. With
``--set model=transformer`` the fit is a Preference Transformer ensemble
(pbrl.nets.preference_transformer), whose per-step reward depends on the steps before it: its output
normaliser and its correlation with the env reward are taken over logged steps each run on the
window of its episode that ends at it, as a relabel runs them.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
import torch

from pbrl import devices
from pbrl.bus import topics as T
from pbrl.config import from_dict, merge, parse_overrides
from pbrl.log.labels import read_labels
from pbrl.log.reader import LogError, LogReader
from pbrl.nets.preference_transformer import (
    PreferenceTransformerEnsemble,
    episode_key,
    episode_windows,
    window_rewards,
)
from pbrl.nets.reward_models import RewardModel, build_reward_model
from pbrl.bus.schema import encode, label_value, unpack
from reward_service.config import RewardServiceConfig
from reward_service.fit_methods.rime import WarmStartData
from reward_service.fit_methods.surf import UnlabelledSegments
from reward_service.pool import PoolError, SegmentPool
from reward_service.training import (
    LabelSet,
    agreement,
    fit,
    preference_logits,
    segment_inputs,
    set_output_normaliser,
    set_output_normaliser_from,
)


def logged_chunks(path: str) -> list:
    """Every logged trajectory chunk (LoggedMessage, log-time order)."""
    with LogReader(path) as log:
        chunks = list(log.messages([T.TRAJ_ALL]))
    if not chunks:
        raise LogError(f"{path} has no trajectory chunks (traj/*)")
    return chunks


def logged_steps(chunks: list, limit: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``limit`` logged steps sampled uniformly: obs [S, ...], action [S, ...], env reward [S]."""
    o = np.concatenate([unpack(m.msg.obs, "obs") for m in chunks])
    a = np.concatenate([unpack(m.msg.action, "action") for m in chunks])
    r = np.concatenate([unpack(m.msg.env_reward, "env_reward") for m in chunks]).astype(np.float64)
    if len(r) > limit:
        idx = np.sort(rng.choice(len(r), limit, replace=False))
        o, a, r = o[idx], a[idx], r[idx]
    return o, a, r


def logged_episode_steps(chunks: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every logged step with its episode: obs [N, ...], action [N, ...], env reward [N], episode
    key [N] (pbrl.nets.preference_transformer.episode_key) and step within the episode [N]."""
    keys = [episode_key(m.msg.header.source_id, m.msg.header.incarnation, m.msg.env_index,
                        unpack(m.msg.episode_id, "episode_id")) for m in chunks]
    return (np.concatenate([unpack(m.msg.obs, "obs") for m in chunks]),
            np.concatenate([unpack(m.msg.action, "action") for m in chunks]),
            np.concatenate([unpack(m.msg.env_reward, "env_reward") for m in chunks]).astype(np.float64),
            np.concatenate(keys),
            np.concatenate([unpack(m.msg.episode_step, "episode_step") for m in chunks]).astype(np.int64))


def normalise_by_windows(model: PreferenceTransformerEnsemble, chunks: list, limit: int,
                         rng: np.random.Generator) -> float:
    """Set a Preference Transformer's output normaliser over the rewards of up to ``limit`` logged
    steps drawn uniformly, each run on its episode window as a relabel runs it; returns the
    Pearson r of those rewards with the env reward."""
    obs, act, env_reward, episode, step = logged_episode_steps(chunks)
    ends = np.arange(len(env_reward))
    if len(ends) > limit:
        ends = np.sort(rng.choice(len(ends), limit, replace=False))
    inputs = model.inputs(obs, None if model.state_only else act)
    windows = episode_windows(episode, step, model.max_length)[ends]
    raw = window_rewards(model, inputs, windows, normalised=False)
    set_output_normaliser_from(model, raw)
    return agreement(raw.mean(0).cpu().numpy(), env_reward[ends])


JUDGED_PAIRS = 2000


@dataclass
class UnqueriedSegments:
    """The logged segments no query used: obs [n, H, ...], action [n, H, ...], env-reward return
    [n]; ``cut`` segments were cut from the log's chunks, ``overlapping`` of them share a step with
    a queried segment and are left out."""

    obs: np.ndarray
    action: np.ndarray
    returns: np.ndarray
    cut: int
    overlapping: int

    def __len__(self) -> int:
        return len(self.returns)

    @property
    def max_pairs(self) -> int:
        return len(self) * (len(self) - 1) // 2


def _steps(seg, horizon: int) -> tuple[tuple[str, int, int], int, int]:
    """A segment's episode (source, env index, episode id) and its env steps [start, start + H).
    Episode ids count from 0 again in a restarted actor, so two episodes may share a key: the
    overlap test then leaves out more, never less."""
    return (seg.source_id, int(seg.env_index), int(seg.episode_id)), int(seg.start_step), int(seg.start_step) + horizon


def unqueried_segments(chunks: list, queries, cfg: RewardServiceConfig) -> UnqueriedSegments:
    """Cut ``chunks`` into segments as the service's pool does and keep those that share no env
    step with any segment of ``queries`` (a padded segment counts as all H steps from its start)."""
    H = cfg.segment_length
    steps = sum(len(unpack(m.msg.episode_id, "episode_id")) for m in chunks)
    ends = sum(int((unpack(m.msg.terminated, "terminated") | unpack(m.msg.truncated, "truncated")).sum())
               for m in chunks)
    pool = SegmentPool(H, steps // H + ends + 1, cfg.short_tail)   # room for every segment: none evicted
    for m in chunks:
        try:
            pool.add_chunk(m.msg, m.msg.header.source_id, m.msg.header.incarnation)
        except PoolError:
            pass                                       # the service refused it too
    queried: dict[tuple, list[tuple[int, int]]] = {}
    for q in queries:
        for seg in (q.left, q.right):
            key, lo, hi = _steps(seg, len(unpack(seg.env_reward, "env_reward")))
            queried.setdefault(key, []).append((lo, hi))
    keep = []
    for sid in pool.recent_sids():
        key, lo, hi = _steps(pool.segment(int(sid)), H)
        if not any(lo < q_hi and q_lo < hi for q_lo, q_hi in queried.get(key, ())):
            keep.append(int(sid))
    keep = np.asarray(keep, np.int64)
    if not len(pool):
        empty = np.zeros((0, H, 0), np.float32)
        return UnqueriedSegments(empty, empty, np.zeros(0), 0, 0)
    return UnqueriedSegments(pool.arrays(keep, "obs"), pool.arrays(keep, "action"),
                             pool.arrays(keep, "env_reward").astype(np.float64).sum(1), len(pool),
                             len(pool) - len(keep))


def draw_pairs(n: int, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` distinct pairs i < j of n segments, drawn uniformly without replacement."""
    cum = np.arange(n) * n - np.arange(n) * (np.arange(n) + 1) // 2     # pairs whose i is below row i
    k = np.sort(rng.choice(n * (n - 1) // 2, count, replace=False))
    i = np.searchsorted(cum, k, side="right") - 1
    return i, i + 1 + (k - cum[i])


def judged_accuracy(model: RewardModel | None, segments: UnqueriedSegments,
                    pairs: tuple[np.ndarray, np.ndarray]) -> float:
    """How often the model orders the test pairs as their env-reward returns do (ties left out):
    a label-free test set, the same for every model scored."""
    i, j = pairs
    decided = segments.returns[i] != segments.returns[j]
    if model is None or not decided.any():
        return math.nan
    used, at = np.unique(np.concatenate([i, j]), return_inverse=True)   # score only the pairs' segments
    x = torch.from_numpy(segment_inputs(segments.obs[used], segments.action[used], model.state_only)).to(model.device)
    with torch.no_grad():
        predicted = torch.cat([model.segment_returns(x[b:b + 1024]).mean(0)
                               for b in range(0, len(x), 1024)]).cpu().numpy()
    pi, pj = predicted[at[:len(i)]], predicted[at[len(i):]]
    return float(((pi > pj) == (segments.returns[i] > segments.returns[j]))[decided].mean())


@dataclass
class OfflineReward:
    model: RewardModel
    labels: int                      # trainable labels fitted (held-out ones included)
    heldout: int
    heldout_accuracy: float          # the refit model on the held-out labels
    online_heldout_accuracy: float   # the run's last model version on the same labels
    env_agreement: float             # Pearson r of r̂ with the env reward over logged steps
    online_env_agreement: float
    judged_accuracy: float           # on the test pairs (env reward judges)
    online_judged_accuracy: float
    segments_cut: int = 0            # segments cut from the logged chunks
    segments_queried: int = 0        # ... sharing a step with a queried segment: left out
    test_segments: int = 0           # ... the rest, the test pairs' segments
    test_pairs: int = 0              # distinct pairs of them judged
    test_decided: int = 0            # ... with unequal env-reward returns (ties left out)
    relabeled: int = 0               # queries a teacher answered (with --teacher)
    changed: int = 0                 # ... whose answer differs from the logged one
    test_set: UnqueriedSegments | None = None           # the test pairs' segments
    pairs: tuple[np.ndarray, np.ndarray] | None = None  # the test pairs judged, indices into test_set

    def lines(self) -> list[str]:
        out = [f"labels: {self.labels} ({self.heldout} held out)",
               f"held-out preference accuracy (on the logged answers): refit {self.heldout_accuracy:.3f}, "
               f"online model {self.online_heldout_accuracy:.3f}",
               f"test set: {self.test_segments:,} logged segments no query used (of {self.segments_cut:,} "
               f"cut from the log's chunks as the pool cuts them; {self.segments_queried:,} share steps "
               f"with a queried segment and are left out)"]
        if self.test_pairs:
            out.append(f"preference accuracy on {self.test_pairs:,} test pairs ({self.test_decided:,} decided) "
                       f"of segments no query used, judged by the env reward: refit {self.judged_accuracy:.3f}, "
                       f"online model {self.online_judged_accuracy:.3f}")
        else:
            out.append("no test pairs: fewer than 2 logged segments are unused by queries")
        out.append(f"r̂ agreement with the env reward (Pearson r): refit {self.env_agreement:.3f}, "
                   f"online model {self.online_env_agreement:.3f}")
        if isinstance(self.model, PreferenceTransformerEnsemble):
            m = self.model
            out.insert(0, f"refit model: Preference Transformer ensemble ({m.members} members, embed {m.embed_dim}, "
                          f"{m.layers} layer(s), {m.heads} heads, segments of up to {m.max_length} steps)")
        if self.relabeled:
            out.insert(0, f"relabeled {self.relabeled} queries: {self.changed} answers changed "
                          f"({self.changed / self.relabeled:.1%})")
        return out


def _accuracy(model: RewardModel | None, left, right, y) -> float:
    decided = y != 0.5
    if model is None or not decided.any():
        return math.nan
    with torch.no_grad():
        logits = preference_logits(model, torch.from_numpy(left[decided]).to(model.device),
                                   torch.from_numpy(right[decided]).to(model.device))
    return float(((logits.mean(0) > 0).cpu().numpy() == (y[decided] > 0.5)).mean())


def refit(path: str, cfg: RewardServiceConfig, relabeled: dict[str, int] | None = None,
          pairs: int | None = None) -> OfflineReward:
    """Fit the ensemble on the log's accepted labels, or on ``relabeled`` (query id -> Choice, a
    teacher's answers to the logged queries) where given, and score it. ``pairs``: test pairs to
    judge (None: JUDGED_PAIRS, or all the log has if fewer); a number the log's unqueried segments
    cannot make is refused before the fit."""
    logged = read_labels(path)
    chunks = logged_chunks(path)
    held_out = unqueried_segments(chunks, logged.queries.values(), cfg)
    if pairs is not None and pairs < 1:
        raise LogError(f"--test-pairs must be at least 1, not {pairs}")
    if pairs is not None and pairs > held_out.max_pairs:
        raise LogError(
            f"{path}: --test-pairs {pairs:,} asks for more test pairs than the log has: of the "
            f"{held_out.cut:,} segments its chunks cut into, {held_out.overlapping:,} share steps with a "
            f"queried segment, which leaves {len(held_out):,} no query used and at most "
            f"{held_out.max_pairs:,} distinct pairs of them; ask for --test-pairs {held_out.max_pairs} or "
            f"fewer (or leave it out), or test on a longer run's log")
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
    template = build_reward_model(cfg, obs_dim, act_dim, data.left.shape[1],
                                  generator=torch.Generator().manual_seed(cfg.seed))
    template.set_input_normaliser(np.concatenate([data.left, data.right]).reshape(-1, template.input_dim))
    obs, act, env_reward = logged_steps(chunks, cfg.norm_samples, rng)
    warm = None
    if cfg.rime_warm_start_steps:  # as the service: the state entropy of logged steps, then fine-tune
        refs, _, _ = logged_steps(chunks, cfg.norm_samples, rng)
        warm = WarmStartData(template.inputs(obs, None if cfg.state_only else act).numpy(),
                             obs.reshape(len(obs), -1), refs.reshape(len(refs), -1))
    unlabelled = surf_segments(logged.queries.values(), cfg) if cfg.surf else None
    result = fit(template, data, cfg, rng, {"surf": unlabelled, "rime_warm_start": warm})
    refit_env_agreement = None
    if isinstance(result.model, PreferenceTransformerEnsemble):   # a step's reward needs its episode
        # its own stream of draws, so that the test pairs below are the MLP refit's
        refit_env_agreement = normalise_by_windows(result.model, chunks, cfg.norm_samples,
                                                   np.random.default_rng((cfg.seed, 1)))
    else:
        set_output_normaliser(result.model, result.model.inputs(obs, None if cfg.state_only else act))

    def env_corr(model: RewardModel | None) -> float:
        if model is None:
            return math.nan
        if model is result.model and refit_env_agreement is not None:
            return refit_env_agreement
        with torch.no_grad():
            predicted = model.predict(obs, None if model.state_only else act)[1].numpy()
        return agreement(predicted, env_reward)

    # held-out accuracy is against the logged answers, also when a teacher relabeled the training set
    truth = data if relabeled is None else label_set(logged.choices).pair_data(cfg.max_labels)
    held = truth.heldout
    left, right, y = truth.left[held], truth.right[held], truth.y[held]
    count = min(JUDGED_PAIRS, held_out.max_pairs) if pairs is None else pairs
    judged = draw_pairs(len(held_out), count, rng)
    return OfflineReward(
        model=result.model, labels=len(data), heldout=int(held.sum()),
        heldout_accuracy=_accuracy(result.model, left, right, y),
        online_heldout_accuracy=_accuracy(logged.online, left, right, y),
        env_agreement=env_corr(result.model), online_env_agreement=env_corr(logged.online),
        judged_accuracy=judged_accuracy(result.model, held_out, judged),
        online_judged_accuracy=judged_accuracy(logged.online, held_out, judged),
        segments_cut=held_out.cut, segments_queried=held_out.overlapping, test_segments=len(held_out),
        test_pairs=count, test_decided=int((held_out.returns[judged[0]] != held_out.returns[judged[1]]).sum()),
        relabeled=len(relabeled or {}), changed=changed, test_set=held_out, pairs=judged)


def surf_segments(queries, cfg: RewardServiceConfig) -> UnlabelledSegments:
    """SURF's unlabelled segments offline: the queried segments (random new pairs of them are
    unlabelled; the test set's segments are never among them), as net inputs [U, H, D], and their
    env returns [U] for the pseudo-labels' audit."""
    segments = [seg for q in queries for seg in (q.left, q.right)]
    obs = np.stack([unpack(seg.obs) for seg in segments])
    act = np.stack([unpack(seg.action) for seg in segments])
    returns = np.array([float(unpack(seg.env_reward).sum()) for seg in segments])
    return UnlabelledSegments(segment_inputs(obs, act, cfg.state_only), returns)


def service_config(path: str, overrides: dict, device: str | None = None) -> RewardServiceConfig:
    """The run's reward_service section (from its log's config) with --set overrides, on
    ``device`` (None: a ``device`` override, else auto; the run's own device setting, which named
    the online machine's, is not taken). A device this machine does not have is refused
    (ConfigError) before anything is read."""
    device = device or overrides.get("device") or "auto"
    devices.resolve(device, "--device")
    with LogReader(path) as log:
        log_config = log.summary().config or {}
    return from_dict(RewardServiceConfig, merge(log_config.get("reward_service") or {},
                                                {**overrides, "device": device}), "reward_service")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl offline reward",
                                description="Refit the reward ensemble from the logged labels.")
    p.add_argument("file", help="a run folder or its log file (all segments are read)")
    p.add_argument("--teacher", help="relabel every logged query with this scripted teacher first")
    p.add_argument("--eps", type=float, help="the mistake teacher's error rate (labeler epsilon)")
    p.add_argument("--seed", type=int, default=0, help="the teacher's seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a reward_service key of the run's config, e.g. epochs=100")
    p.add_argument("--test-pairs", type=int, metavar="N",
                   help=f"judge N distinct pairs of logged segments no query used (default {JUDGED_PAIRS:,}, "
                        "or all the log has if fewer); refused when the log has fewer")
    p.add_argument("--out", help="write the refit model (RewardModelSnapshot) to this file")
    p.add_argument("--device", help="auto (default: CUDA if torch sees one), cpu, cuda or cuda:N")
    args = p.parse_args(argv)
    cfg = service_config(args.file, parse_overrides(args.set), args.device)
    relabeled = None
    if args.teacher:
        from labeler.config import LabelerConfig
        from offline.label import relabel_log

        values = {"teacher": args.teacher, "seed": args.seed}
        if args.eps is not None:
            values["epsilon"] = args.eps
        relabeled = relabel_log(args.file, from_dict(LabelerConfig, values, "labeler"))
    result = refit(args.file, cfg, relabeled, args.test_pairs)
    print("\n".join(result.lines()))
    if args.out:
        with open(args.out, "wb") as f:
            f.write(encode(result.model.to_snapshot()))
        print(f"refit model written to {args.out}")
    return 0
