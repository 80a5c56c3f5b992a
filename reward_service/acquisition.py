"""Acquisition functions: which candidate pairs to ask a labeler about.

:func:`choose` is the service's one entry point, and this module the one place that knows the
functions by name (:data:`NAMES`, which the config checks against). Scores are pure functions of
the per-member preference probabilities p [K, N] (p[k, n] = P̂_k[σ⁰ ≻ σ¹] of candidate n); higher
is more worth asking. k-center greedy works on candidate features instead, and uniform /
near_on_policy ignore the model (near_on_policy differs in where its candidates come from: the
last N episodes, see ``SegmentPool.draw_pairs``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

_EPS = 1e-12


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) in nats, elementwise; 0 at p in {0, 1}."""
    p = np.clip(p, _EPS, 1 - _EPS)
    return -(p * np.log(p) + (1 - p) * np.log(1 - p))


def disagreement(p: np.ndarray) -> np.ndarray:
    """Std over members of p: [K, N] -> [N] (Christiano et al.'s choice)."""
    return p.std(axis=0)


def entropy(p: np.ndarray) -> np.ndarray:
    """Entropy of the mean prediction H(p̄): [K, N] -> [N]."""
    return binary_entropy(p.mean(axis=0))


def bald(p: np.ndarray) -> np.ndarray:
    """Mutual information H(p̄) - mean_k H(p_k): [K, N] -> [N]. Zero where all members say 0.5;
    high where members are confident and disagree."""
    return np.maximum(binary_entropy(p.mean(axis=0)) - binary_entropy(p).mean(axis=0), 0.0)


def variation_ratio(p: np.ndarray) -> np.ndarray:
    """1 - max(p̄, 1 - p̄): [K, N] -> [N]."""
    m = p.mean(axis=0)
    return 1.0 - np.maximum(m, 1.0 - m)


SCORES = {"disagreement": disagreement, "entropy": entropy, "bald": bald,
          "variation_ratio": variation_ratio}
MODEL_FREE = ("uniform", "near_on_policy")
NAMES = ("uniform", *SCORES, "kcenter", "near_on_policy")
KCENTER_LABELLED_PAIRS = 2000   # the most recent labelled pairs k-center keeps its picks away from


def kcenter_greedy(features: np.ndarray, m: int, centers: np.ndarray | None = None) -> np.ndarray:
    """Greedy k-center cover: pick ``m`` of ``features`` [N, D], each the candidate farthest from
    everything picked so far and from ``centers`` [C, D] (e.g. already labelled pairs)."""
    n = len(features)
    m = min(m, n)
    f = features.astype(np.float32, copy=False)
    sq = np.einsum("nd,nd->n", f, f)
    if centers is not None and len(centers):
        c = centers.astype(np.float32, copy=False)
        nearest = np.full(n, np.inf, np.float32)
        for i in range(0, len(c), 512):  # bounded memory: [N, 512] distances at a time
            block = c[i:i + 512]
            d = sq[:, None] - 2 * f @ block.T + np.einsum("cd,cd->c", block, block)[None, :]
            nearest = np.minimum(nearest, d.min(axis=1))
        first = int(np.argmax(nearest))
    else:
        nearest = np.full(n, np.inf, np.float32)
        first = int(np.argmax(sq - sq.mean()))  # the candidate farthest out, deterministically
    picked = [first]
    for _ in range(m - 1):
        last = f[picked[-1]]
        nearest = np.minimum(nearest, sq - 2 * f @ last + last @ last)
        nearest[picked] = -np.inf
        picked.append(int(np.argmax(nearest)))
    return np.asarray(picked, np.int64)


def select(name: str, m: int, rng: np.random.Generator, p: np.ndarray | None = None,
           features: np.ndarray | None = None, centers: np.ndarray | None = None,
           n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the ``m`` candidates to ask about, and their scores.

    ``p`` [K, N] is needed by the score functions, ``features`` [N, D] by kcenter; the model-free
    choices need only ``n`` (or either array, for N). Ties are broken at random."""
    count = n if n is not None else (p.shape[1] if p is not None else len(features))
    m = min(m, count)
    if name in MODEL_FREE:
        idx = rng.choice(count, m, replace=False)
        return idx, np.zeros(m)
    if name == "kcenter":
        if features is None:
            raise ValueError("kcenter needs candidate features")
        idx = kcenter_greedy(features, m, centers)
        return idx, np.zeros(m)
    if name not in SCORES:
        raise ValueError(f"unknown acquisition function {name!r}; known: {', '.join(NAMES)}")
    if p is None:
        raise ValueError(f"{name} needs per-member probabilities p [K, N]")
    scores = SCORES[name](p)
    shuffle = rng.permutation(count)
    idx = shuffle[np.argsort(-scores[shuffle], kind="stable")[:m]]
    return idx, scores[idx]


@dataclass
class Chosen:
    """Pairs to ask about: pool segment ids ``left``/``right`` [m] and their ``scores`` [m], chosen
    by ``name`` (uniform where a score function has no model to score with yet)."""

    name: str
    left: np.ndarray
    right: np.ndarray
    scores: np.ndarray


def choose(name: str, m: int, pool, rng: np.random.Generator, *, oversampling: int, recent_episodes: int,
           pair_probs: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
           segment_features: Callable[[np.ndarray], np.ndarray],
           labelled_pairs: Callable[[int], np.ndarray | None]) -> Chosen | None:
    """Choose ``m`` pairs of ``pool`` segments (a ``SegmentPool``) by the acquisition function
    ``name`` from ``m * oversampling`` random candidate pairs; near_on_policy draws them from the
    last ``recent_episodes`` episodes. None when the pool holds no candidate pair there.

    ``pair_probs(left, right)``: per-member P[left ≻ right] [K, N] of candidate pairs (None
    without a model); ``segment_features(sids)``: features [n, F] of segments and
    ``labelled_pairs(limit)``: features [C, 2F] of up to ``limit`` recent labelled pairs (None
    without labels), both for kcenter."""
    if pair_probs is None and name in SCORES:
        name = "uniform"
    left, right = pool.draw_pairs(m * oversampling, rng, recent_episodes if name == "near_on_policy" else 0)
    count = len(left)
    if count == 0:
        return None
    p = features = centers = None
    if name in SCORES:
        p = pair_probs(left, right)
    elif name == "kcenter":
        features, centers = _standardised(np.concatenate([segment_features(left), segment_features(right)], axis=1),
                                          labelled_pairs(KCENTER_LABELLED_PAIRS))
    idx, scores = select(name, m, rng, p=p, features=features, centers=centers, n=count)
    return Chosen(name, left[idx], right[idx], scores)


def _standardised(candidates: np.ndarray, centers: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Both standardised per dimension over the two together."""
    both = candidates if centers is None else np.concatenate([candidates, centers])
    mu, sd = both.mean(0), both.std(0) + 1e-6
    return (candidates - mu) / sd, None if centers is None else (centers - mu) / sd
