"""Acquisition functions: which candidate pairs to ask a labeler about.

Scores are pure functions of the per-member preference probabilities p [K, N]
(p[k, n] = P̂_k[σ⁰ ≻ σ¹] of candidate n); higher is more worth asking. k-center greedy works on
candidate features instead, and uniform / near_on_policy ignore the model (near_on_policy differs
in where its candidates come from: the last N episodes, see ``SegmentPool.draw_pairs``).
"""

from __future__ import annotations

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
        raise ValueError(f"unknown acquisition function {name!r}; known: uniform, near_on_policy, "
                         f"kcenter, {', '.join(SCORES)}")
    if p is None:
        raise ValueError(f"{name} needs per-member probabilities p [K, N]")
    scores = SCORES[name](p)
    shuffle = rng.permutation(count)
    idx = shuffle[np.argsort(-scores[shuffle], kind="stable")[:m]]
    return idx, scores[idx]
