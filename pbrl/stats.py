"""Statistics over a handful of seeds, the way rliable (Agarwal et al. 2021) reports them.

    mean(x)                         the sample mean
    iqm(x)                          interquartile mean: scipy.stats.trim_mean(x, 0.25), rliable's
                                    aggregate_iqm: floor(n/4) values cut from each end, the rest averaged
    bootstrap_ci(x, statistic=mean) percentile bootstrap interval of a statistic over the seeds
    bootstrap_difference_ci(a, b)   the same for statistic(a) - statistic(b), two groups of seeds

Numpy only (rliable itself pulls in pandas, statsmodels, arch and seaborn). Every function takes
the values along the last axis, so a statistic applies to a batch of resamples at once.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

DEFAULT_RESAMPLES = 10_000
DEFAULT_CONFIDENCE = 0.95
DEFAULT_SEED = 0


def mean(values) -> np.ndarray | float:
    """The mean along the last axis."""
    return np.mean(np.asarray(values, dtype=float), axis=-1)


def iqm(values) -> np.ndarray | float:
    """The interquartile mean along the last axis, as rliable computes it (scipy's
    ``trim_mean(x, proportiontocut=0.25)``): sorted, ``floor(n / 4)`` values cut from each end,
    the rest averaged with equal weight. With fewer than 4 values nothing is cut: the mean."""
    x = np.sort(np.asarray(values, dtype=float), axis=-1)
    n = x.shape[-1]
    if n == 0:
        raise ValueError("iqm of no values")
    cut = int(0.25 * n)
    return np.mean(x[..., cut:n - cut], axis=-1)


def bootstrap_ci(values, statistic: Callable = mean, resamples: int = DEFAULT_RESAMPLES,
                 confidence: float = DEFAULT_CONFIDENCE, seed: int = DEFAULT_SEED) -> tuple[float, float]:
    """The percentile bootstrap interval of ``statistic`` over ``values`` (one per seed): draw
    ``resamples`` samples of n values with replacement (``np.random.default_rng(seed)``, indices
    ``integers(0, n, (resamples, n))``), apply ``statistic`` to each (along the last axis), and
    take the (1 - confidence)/2 and (1 + confidence)/2 percentiles of the results (numpy's linear
    interpolation). One value gives the interval (x, x); ``seed`` makes it repeatable."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"bootstrap_ci takes a non-empty 1-d array of values, not shape {x.shape}")
    _check(resamples, confidence)
    rng = np.random.default_rng(seed)
    draws = x[rng.integers(0, x.size, size=(resamples, x.size))]
    return _percentiles(np.asarray(statistic(draws), dtype=float), confidence)


def _check(resamples: int, confidence: float) -> None:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be between 0 and 1, not {confidence}")
    if resamples < 1:
        raise ValueError(f"resamples must be at least 1, not {resamples}")


def _percentiles(estimates: np.ndarray, confidence: float, axis=None):
    """The (1 - confidence)/2 and (1 + confidence)/2 percentiles of bootstrap estimates."""
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(estimates, [tail, 100 - tail], axis=axis)
    return (float(low), float(high)) if axis is None else (low, high)


def bootstrap_band(curves, resamples: int = DEFAULT_RESAMPLES, confidence: float = DEFAULT_CONFIDENCE,
                   seed: int = DEFAULT_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise percentile bootstrap interval of the mean curve: ``curves`` is (seeds, points);
    the same resampled seeds are used at every point (whole curves are resampled)."""
    y = np.asarray(curves, dtype=float)
    if y.ndim != 2 or y.shape[0] == 0:
        raise ValueError(f"bootstrap_band takes a (seeds, points) array, not shape {y.shape}")
    rng = np.random.default_rng(seed)
    seeds = y.shape[0]
    picks = rng.integers(0, seeds, size=(resamples, seeds))
    # how often each seed was drawn, per resample: the resampled means are one matrix product
    counts = np.zeros((resamples, seeds))
    np.add.at(counts, (np.arange(resamples)[:, None], picks), 1)
    means = counts @ y / seeds                      # (resamples, points)
    return _percentiles(means, confidence, axis=0)


def bootstrap_difference_ci(a, b, statistic: Callable = mean, resamples: int = DEFAULT_RESAMPLES,
                            confidence: float = DEFAULT_CONFIDENCE,
                            seed: int = DEFAULT_SEED) -> tuple[float, float]:
    """The percentile bootstrap interval of ``statistic(a) - statistic(b)`` for two independent
    groups of seeds, each resampled with replacement on its own: an interval that excludes 0 says
    the two settings differ at that confidence."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.ndim != 1 or y.ndim != 1 or not x.size or not y.size:
        raise ValueError("bootstrap_difference_ci takes two non-empty 1-d arrays of values")
    _check(resamples, confidence)
    rng = np.random.default_rng(seed)
    diffs = (np.asarray(statistic(x[rng.integers(0, x.size, (resamples, x.size))]), float)
             - np.asarray(statistic(y[rng.integers(0, y.size, (resamples, y.size))]), float))
    return _percentiles(diffs, confidence)
