"""Acquisition functions: which candidate pairs to ask a labeler about.

:func:`choose` is the service's one entry point. The functions are registered by name
(:data:`ACQUISITIONS`; :func:`names` is what the config checks ``reward_service.acquisition``
against), so that a new one is one file (in-tree, or out of tree through reward_service.extensions):

    @register_score("confident", tiebreak=entropy)     # a score per pair: top m asked
    def confident(p):                                  # p [K, N] -> [N], higher: more worth asking
        return np.abs(p.mean(axis=0) - 0.5)

    @register("my_batch", uses_features=True)          # a whole selector
    def my_batch(candidates, m, rng):                  # -> (indices [m], scores [m])
        ...

All but the model-free ones work on the per-member preference probabilities p [K, N] (p[k, n] =
P̂_k[σ⁰ ≻ σ¹] of candidate n, K ensemble members, N candidate pairs).

- Scores (:data:`SCORES`, top m by score, higher is more worth asking): disagreement (std over
  members), entropy H(p̄), BALD H(p̄) − mean_k H(p_k), and the vote-based variation ratio
  (Freeman 1965): each member votes, score 1 − (votes for the modal answer)/K.
  With few members its values tie often; ties are broken by H(p̄) (its ``tiebreak``), then at
  random.
- k-center greedy (BPref) covers the candidates' features [N, D], away from already labelled
  pairs; kcenter_disagreement / kcenter_entropy (BPref's kcenter_disagree_sampling /
  kcenter_entropy_sampling) first keep the most uncertain :data:`KCENTER_UNCERTAIN_FRACTION` of
  the candidates by that score, then cover those.
- batchbald (Kirsch et al. 2019): greedy maximisation of the batch's joint mutual information
  with the members, so that a batch does not ask m times about the same thing; exact for up to
  1 + log2(:data:`BATCHBALD_MAX_CONFIGS`) pairs, configurations of like member posteriors merged
  past that (:func:`batchbald`).
- uniform and near_on_policy ignore the model (near_on_policy differs in where its candidates come
  from: the last N episodes, see ``SegmentPool.draw_pairs``).

Repeated CartPole (the active reward modelling thesis, §6.5): :class:`RepeatedPair` adds copies of
one fixed pair to every acquisition's candidates and counts how often the queries ask it again.
Once one copy is labelled another tells the model nothing new, so an acquisition function whose
uncertainty is sound stops asking it, while uniform asks it in proportion to its copies.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-12


@dataclass
class Candidates:
    """What a selector chooses among: ``count`` candidate pairs; ``p`` [K, N] their per-member
    probabilities (for selectors that use the model); ``features`` [N, D] and ``centers`` [C, D]
    the candidates' and the recently labelled pairs' standardised features (for those that use
    features; centers None without labels)."""

    count: int
    p: np.ndarray | None = None
    features: np.ndarray | None = None
    centers: np.ndarray | None = None


Selector = Callable[[Candidates, int, np.random.Generator], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Acquisition:
    """A registered acquisition function: ``select(candidates, m, rng)`` -> indices of the m pairs
    to ask about (m at most the candidates) and their scores [m]. ``uses_model``: it needs p
    (without a model yet, ``without_model`` runs instead); ``uses_features``: it needs features;
    ``recent_episodes``: its candidates come from the last near_on_policy_episodes episodes."""

    select: Selector
    uses_model: bool = True
    uses_features: bool = False
    without_model: str = "uniform"
    recent_episodes: bool = False


ACQUISITIONS: dict[str, Acquisition] = {}   # by name, in registration order
SCORES: dict[str, Callable[[np.ndarray], np.ndarray]] = {}   # the per-pair scores among them


def register(name: str, *, uses_model: bool = True, uses_features: bool = False,
             without_model: str = "uniform", recent_episodes: bool = False):
    """Decorator: register a selector ``select(candidates, m, rng) -> (indices [m], scores [m])``
    as acquisition function ``name`` (see :class:`Acquisition`). A name taken already is a
    ValueError, and so is a ``without_model`` that is not a registered model-free one."""
    def add(select: Selector) -> Selector:
        if name in ACQUISITIONS:
            raise ValueError(f"acquisition function {name!r} is already registered")
        if uses_model and (without_model not in ACQUISITIONS or ACQUISITIONS[without_model].uses_model):
            raise ValueError(f"acquisition function {name!r}: without_model={without_model!r} must name a "
                             f"registered acquisition function that does not use the model")
        ACQUISITIONS[name] = Acquisition(select, uses_model, uses_features, without_model, recent_episodes)
        return select
    return add


def register_score(name: str, tiebreak: Callable[[np.ndarray], np.ndarray] | None = None):
    """Decorator: register ``score(p [K, N]) -> [N]`` (higher: more worth asking) as acquisition
    function ``name``, which asks about the m candidates of the highest scores, ties broken by the
    higher ``tiebreak(p)`` where given, then at random; uniform while there is no model."""
    def add(score: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
        def select(candidates: Candidates, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
            scores = score(candidates.p)
            idx = _top(scores, m, rng, None if tiebreak is None else tiebreak(candidates.p))
            return idx, scores[idx]

        register(name)(select)
        SCORES[name] = score
        return score
    return add


def names() -> tuple[str, ...]:
    """Every registered acquisition function's name (what reward_service.acquisition takes)."""
    return tuple(ACQUISITIONS)


@register("uniform", uses_model=False)
def uniform(candidates: Candidates, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """m candidates at random, without replacement."""
    return rng.choice(candidates.count, m, replace=False), np.zeros(m)


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) in nats, elementwise; 0 at p in {0, 1}. In float64 (1 - 1e-12 is 1 in float32)."""
    p = np.clip(np.asarray(p, np.float64), _EPS, 1 - _EPS)
    return -(p * np.log(p) + (1 - p) * np.log(1 - p))


@register_score("disagreement")
def disagreement(p: np.ndarray) -> np.ndarray:
    """Std over members of p: [K, N] -> [N] (Christiano et al.'s choice)."""
    return p.std(axis=0)


@register_score("entropy")
def entropy(p: np.ndarray) -> np.ndarray:
    """Entropy of the mean prediction H(p̄): [K, N] -> [N]."""
    return binary_entropy(p.mean(axis=0))


@register_score("bald")
def bald(p: np.ndarray) -> np.ndarray:
    """Mutual information H(p̄) - mean_k H(p_k): [K, N] -> [N]. Zero where all members say 0.5;
    high where members are confident and disagree."""
    return np.maximum(binary_entropy(p.mean(axis=0)) - binary_entropy(p).mean(axis=0), 0.0)


@register_score("variation_ratio", tiebreak=entropy)
def variation_ratio(p: np.ndarray) -> np.ndarray:
    """Vote-based variation ratio 1 - f/K: [K, N] -> [N], f the votes for the modal answer.

    Member k votes σ⁰ where p_k > 0.5 and σ¹ where p_k < 0.5; a member at exactly 0.5 has no
    preference and gives half a vote to each. So 0 where all members agree, at most 1/2 (an even
    split, or every member at 0.5). This is Freeman's (1965) statistic, the share of observations
    off the mode, over the members as posterior samples. The active reward modelling thesis
    (§4.2.3) writes it 1 - max_c p(y = c) with the averaged prediction p̄, which for two answers
    ranks exactly like H(p̄); counting votes is what makes it a different function. Its values
    are multiples of 1/(2K) and tie often: ties are broken by H(p̄)."""
    k = p.shape[0]
    votes = (p > 0.5).sum(axis=0) + 0.5 * (p == 0.5).sum(axis=0)   # for σ⁰, in halves exactly
    return 1.0 - np.maximum(votes, k - votes) / k


KCENTER_LABELLED_PAIRS = 2000   # the most recent labelled pairs k-center keeps its picks away from
KCENTER_UNCERTAIN_FRACTION = 0.5  # kcenter_<score> covers this most uncertain part of the candidates
                                  # (BPref: half of mb_size * large_batch), at least m of them
BATCHBALD_MAX_CONFIGS = 1024    # batchbald: exact over the chosen pairs' label configurations while
                                # they number at most this (11 pairs); past it, merged down to this
BATCHBALD_LAZY_BLOCK = 64       # batchbald: candidates whose gain is re-evaluated together


def _top(scores: np.ndarray, m: int, rng: np.random.Generator, secondary: np.ndarray | None = None) -> np.ndarray:
    """Indices of the ``m`` highest ``scores``, ties broken by the higher ``secondary``, then at random."""
    shuffle = rng.permutation(len(scores))
    keys = (-scores[shuffle],) if secondary is None else (-secondary[shuffle], -scores[shuffle])
    return shuffle[np.lexsort(keys)[:m]]   # lexsort: the last key first, stable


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


def kcenter_uncertain(scores: np.ndarray, features: np.ndarray, m: int, rng: np.random.Generator,
                      centers: np.ndarray | None = None,
                      fraction: float = KCENTER_UNCERTAIN_FRACTION) -> np.ndarray:
    """BPref's k-center among the uncertain: keep the ``max(m, ceil(fraction * N))`` candidates of
    the highest ``scores`` [N] (ties at random), then :func:`kcenter_greedy` ``m`` of them on
    ``features`` [N, D], away from ``centers``. Indices into the N candidates."""
    keep = _top(scores, max(m, math.ceil(fraction * len(scores))), rng)
    return keep[kcenter_greedy(features[keep], m, centers)]


def batchbald(p: np.ndarray, m: int, rng: np.random.Generator,
              max_configs: int = BATCHBALD_MAX_CONFIGS) -> tuple[np.ndarray, np.ndarray]:
    """Greedy BatchBALD over the K members as equally likely models w: indices of ``m`` of the N
    candidates of ``p`` [K, N], and each pick's gain in the batch's joint mutual information.

    The joint MI of a batch B is I(y_B; w) = H(y_B) - Σ_{i∈B} mean_k H(y_i | k), where
    P(y_B) = mean_k Π_i p_ki^{y_i} (1 - p_ki)^{1-y_i} is a mixture of K product distributions
    over the 2^|B| label configurations. Adding candidate n to B adds
    H(y_n | y_B) - mean_k H(y_n | k), with H(y_n | y_B) = Σ_c P(c) H(Σ_k P(k | c) p_kn) over the
    configurations c of B; greedy takes the candidate of the largest gain (ties at random) and
    splits every configuration c into c + (y_n = 1) and c + (y_n = 0). The gains sum to the
    batch's joint MI, and the first is BALD. A candidate's gain never grows as B does (more
    labels, lower H(y_n | y_B)), so each step re-evaluates only the candidates whose last gain
    could still beat the best fresh one (lazy greedy), and picks what evaluating all would.

    Exact while B has at most ``max_configs`` configurations: the first 1 + log2(max_configs)
    picks. Past that, configurations whose member posteriors P(k | c) round to the same point of
    a grid on the simplex are merged (weights summed, posteriors averaged by weight), the grid
    coarsened until at most ``max_configs`` remain. The merged state is the exact one given a
    coarser record of the batch's labels (which group, not which configuration), so each later
    gain is I(y_n; w | that record) >= the exact one, by little where the merged posteriors are
    close (and lazy greedy's bounds hold only nearly). The joint MI is at most log K: with a
    small ensemble, late picks in a large batch gain little, and a second copy of a pair the
    members are not certain of (a second noisy label of it) can then come out on top."""
    k, n = p.shape
    m = min(m, n)
    p = np.clip(p.astype(np.float64), _EPS, 1 - _EPS)
    expected = binary_entropy(p).mean(axis=0)       # mean_k H(y_n | k) [N]
    post = np.full((k, 1), 1.0 / k)                  # P(k | c) [K, C]
    weight = np.ones(1)                              # P(c) [C]
    grid = 1 << 20                                   # the merging grid (past max_configs)
    rank = rng.permutation(n)                        # the order among equal gains
    gain = bald(p)                                   # the gains with B empty, then upper bounds
    fresh = np.ones(n, bool)                         # gain[n] is n's gain with the B of now
    taken = np.zeros(n, bool)
    chosen, gains = [], []
    while True:
        order = np.lexsort((rank, -np.where(taken, -np.inf, gain)))
        order = order[~taken[order]]
        if not fresh[order[0]]:
            stale = order[~fresh[order]][:BATCHBALD_LAZY_BLOCK]
            predictive = post.T @ p[:, stale]                # P(y_n = 1 | c) [C, block]
            gain[stale] = weight @ binary_entropy(predictive) - expected[stale]
            fresh[stale] = True
            continue
        j = int(order[0])
        chosen.append(j)
        gains.append(max(gain[j], 0.0))
        taken[j] = True
        if len(chosen) == m:
            break
        fresh[:] = False
        q = p[:, j:j + 1]                                            # P(y_j = 1 | k) [K, 1]
        both = np.concatenate([post * q, post * (1 - q)], axis=1)   # c + (y_j = 1), c + (y_j = 0)
        mass = both.sum(axis=0)                                     # P(y_j | c)
        weight, post = np.concatenate([weight, weight]) * mass, both / mass
        if len(weight) > max_configs:
            weight, post, grid = _merge_configs(weight, post, max_configs, min(2 * grid, 1 << 20))
    return np.asarray(chosen, np.int64), np.asarray(gains)


def _merge_configs(weight: np.ndarray, post: np.ndarray, most: int, grid: int) -> tuple[np.ndarray, np.ndarray, int]:
    """At most ``most`` configurations out of ``weight`` [C] and ``post`` [K, C]: those whose
    posteriors round to the same multiple of 1/``grid`` merged, the grid halved until few enough
    (and returned, to start the next merge from twice it)."""
    mix = np.random.default_rng(0).integers(1, 2**62, post.shape[0], dtype=np.uint64) | np.uint64(1)
    while True:   # a point of the grid -> one 64-bit key (a chance collision merges two more)
        keys = (np.rint(post.T * grid).astype(np.uint64) * mix).sum(axis=1)
        _, group = np.unique(keys, return_inverse=True)
        if group.max() < most or grid == 1:
            break
        grid //= 2
    merged = np.bincount(group, weight)
    post = np.stack([np.bincount(group, weight * row) for row in post]) / np.maximum(merged, 1e-300)
    return merged, post, grid


@register("kcenter", uses_model=False, uses_features=True)
def _kcenter(candidates: Candidates, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return kcenter_greedy(candidates.features, m, candidates.centers), np.zeros(m)


def _kcenter_of(score: Callable[[np.ndarray], np.ndarray]) -> Selector:
    """kcenter_<score>: :func:`kcenter_uncertain` by ``score``, scored by it."""
    def select(candidates: Candidates, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        scores = score(candidates.p)
        idx = kcenter_uncertain(scores, candidates.features, m, rng, candidates.centers)
        return idx, scores[idx]
    return select


register("kcenter_disagreement", uses_features=True, without_model="kcenter")(_kcenter_of(disagreement))
register("kcenter_entropy", uses_features=True, without_model="kcenter")(_kcenter_of(entropy))


@register("batchbald")
def _batchbald(candidates: Candidates, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return batchbald(candidates.p, m, rng)


register("near_on_policy", uses_model=False, recent_episodes=True)(uniform)


def registered(name: str) -> Acquisition:
    """The acquisition function registered as ``name``; ValueError naming the known ones."""
    if name not in ACQUISITIONS:
        raise ValueError(f"unknown acquisition function {name!r}; known: {', '.join(ACQUISITIONS)}")
    return ACQUISITIONS[name]


def select(name: str, m: int, rng: np.random.Generator, p: np.ndarray | None = None,
           features: np.ndarray | None = None, centers: np.ndarray | None = None,
           n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the ``m`` candidates to ask about, and their scores.

    ``p`` [K, N] is needed by the functions that use the model (the score functions, batchbald,
    kcenter_<score>), ``features`` [N, D] by those that use features (kcenter, kcenter_<score>);
    the model-free choices need only ``n`` (or either array, for N). Ties are broken at random
    (variation_ratio's first by H(p̄)). Scores: the function's own (kcenter: 0; kcenter_<score>:
    that score; batchbald: each pick's joint-MI gain)."""
    count = n if n is not None else (p.shape[1] if p is not None else len(features))
    m = min(m, count)
    function = registered(name)
    if function.uses_features and features is None:
        raise ValueError(f"{name} needs candidate features")
    if function.uses_model and p is None:
        raise ValueError(f"{name} needs per-member probabilities p [K, N]")
    return function.select(Candidates(count, p, features, centers), m, rng)


@dataclass
class RepeatedPair:
    """``copies`` copies of one fixed pair, added to every acquisition's candidates, and the count
    of the queries that asked it.

    The thesis copies one of the 50 candidate pairs of a round 50 times and acquires its 5 labels
    one at a time over that same set of 100. Here each acquisition draws fresh candidates, so the
    pair is fixed for the run, not the round: it is the first candidate of the first acquisition
    (a uniform draw from the pool), and a new one is taken the same way when either of its
    segments has left the pool (``pairs`` counts them). Not saved: a restarted service takes a new
    pair and counts from 0. The thesis's set-up in these terms: acquisition_size 1 (a refit after
    each label), oversampling 50, 50 copies.

    A query asks the pair when its segments are the pair's, in either order (a copy, or the pair
    drawn again as an ordinary candidate). ``asked``: such queries; ``asked_again``: those after
    the first of each pair (each one a label that told the model nothing new); ``queries``: every
    query chosen while the copies were among the candidates."""

    copies: int
    left: int = -1
    right: int = -1
    pairs: int = 0
    asked: int = 0
    asked_again: int = 0
    queries: int = 0
    _asked_this_pair: int = field(default=0, init=False, repr=False)

    def candidates(self, pool, first_left: int, first_right: int) -> tuple[np.ndarray, np.ndarray]:
        """The copies (left, right) [copies] for an acquisition whose first drawn candidate is
        (``first_left``, ``first_right``): the pair that becomes the fixed one when there is none."""
        if self.left < 0 or min(self.left, self.right) < pool.oldest_sid:
            self.left, self.right = int(first_left), int(first_right)
            self.pairs += 1
            self._asked_this_pair = 0
        return np.full(self.copies, self.left, np.int64), np.full(self.copies, self.right, np.int64)

    def count(self, left: np.ndarray, right: np.ndarray) -> int:
        """Count queries (left, right) [m] just issued; returns how many asked the pair."""
        left, right = np.asarray(left), np.asarray(right)
        hits = int((((left == self.left) & (right == self.right))
                    | ((left == self.right) & (right == self.left))).sum())
        self.asked_again += hits - (hits > 0 and self._asked_this_pair == 0)
        self._asked_this_pair += hits
        self.asked += hits
        self.queries += len(left)
        return hits

    def metrics(self) -> dict[str, float]:
        return {"repeat_pair/copies": self.copies, "repeat_pair/pairs": self.pairs,
                "repeat_pair/queries": self.queries, "repeat_pair/asked": self.asked,
                "repeat_pair/asked_again": self.asked_again,
                "repeat_pair/fraction": self.asked / self.queries if self.queries else math.nan}


@dataclass
class Chosen:
    """Pairs to ask about: pool segment ids ``left``/``right`` [m] and their ``scores`` [m], chosen
    by ``name`` (uniform, or kcenter for kcenter_<score>, where there is no model to score with yet)."""

    name: str
    left: np.ndarray
    right: np.ndarray
    scores: np.ndarray


def choose(name: str, m: int, pool, rng: np.random.Generator, *, oversampling: int, recent_episodes: int,
           pair_probs: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
           segment_features: Callable[[np.ndarray], np.ndarray],
           labelled_pairs: Callable[[int], np.ndarray | None],
           repeated: RepeatedPair | None = None) -> Chosen | None:
    """Choose ``m`` pairs of ``pool`` segments (a ``SegmentPool``) by the acquisition function
    ``name`` from ``m * oversampling`` random candidate pairs; near_on_policy draws them from the
    last ``recent_episodes`` episodes. None when the pool holds no candidate pair there. With
    ``repeated``, its copies of the fixed pair join the candidates (the caller counts the result).

    ``pair_probs(left, right)``: per-member P[left ≻ right] [K, N] of candidate pairs (None
    without a model: the score functions and batchbald fall back to uniform, kcenter_<score> to
    kcenter); ``segment_features(sids)``: features [n, F] of segments and
    ``labelled_pairs(limit)``: features [C, 2F] of up to ``limit`` recent labelled pairs (None
    without labels), both for kcenter and kcenter_<score>."""
    function = registered(name)
    if pair_probs is None and function.uses_model:
        name = function.without_model
        function = registered(name)
    left, right = pool.draw_pairs(m * oversampling, rng, recent_episodes if function.recent_episodes else 0)
    if len(left) == 0:
        return None
    if repeated is not None:
        copies = repeated.candidates(pool, left[0], right[0])
        left, right = np.concatenate([left, copies[0]]), np.concatenate([right, copies[1]])
    count = len(left)
    p = features = centers = None
    if function.uses_model:
        p = pair_probs(left, right)
    if function.uses_features:
        features, centers = _standardised(np.concatenate([segment_features(left), segment_features(right)], axis=1),
                                          labelled_pairs(KCENTER_LABELLED_PAIRS))
    idx, scores = select(name, m, rng, p=p, features=features, centers=centers, n=count)
    return Chosen(name, left[idx], right[idx], scores)


def _standardised(candidates: np.ndarray, centers: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Both standardised per dimension over the two together."""
    both = candidates if centers is None else np.concatenate([candidates, centers])
    mu, sd = both.mean(0), both.std(0) + 1e-6
    return (candidates - mu) / sd, None if centers is None else (centers - mu) / sd
