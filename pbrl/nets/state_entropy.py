"""PEBBLE's unsupervised pre-training reward: a particle estimate of state entropy.

r_int(s) = log(c + ‖s − s_k‖), s_k the k-th nearest neighbour of s among a sample of states from
the replay buffer (Lee, Smith, Abbeel 2021; Liu & Abbeel's APT before it), divided by a running
estimate of its standard deviation as BPref does, so its scale does not depend on the env's units.
Rewarding distance to the k-th neighbour pushes the agent towards sparsely visited states, which
spreads out the behaviour the first preference queries will compare.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from pbrl.nets.policy import RunningMeanStd

# rows of the query batch per distance block: block size rows × refs stays near 16M floats (64 MB)
_BLOCK_ELEMENTS = 1 << 24


def kth_neighbour_distance(x: Tensor, refs: Tensor, k: int) -> Tensor:
    """Exact Euclidean distance from each row of ``x`` [B, D] to its k-th nearest row of ``refs``
    [N, D] (k = 1: the nearest), computed in blocks of rows with ``torch.cdist``."""
    if not 1 <= k <= refs.shape[0]:
        raise ValueError(f"k={k} needs 1 <= k <= {refs.shape[0]} reference states")
    rows = max(1, _BLOCK_ELEMENTS // max(1, refs.shape[0]))
    return torch.cat([_kth_smallest(torch.cdist(x[start:start + rows], refs), k)
                      for start in range(0, x.shape[0], rows)])


def _kth_smallest(d: Tensor, k: int) -> Tensor:
    """The k-th smallest value of each row of ``d`` [B, N], exactly.

    A full-width ``topk`` costs ~2x the distances themselves on a CPU, a row minimum a tenth of
    that. So: cut each row into ~√N blocks; the k blocks with the smallest minima hold the row's
    k smallest values (any value below the k-th smallest block minimum lies in one of them; ties
    leave the k-th value unchanged); ``topk`` over those k blocks alone."""
    n = d.shape[1]
    width = max(k, math.isqrt(n))
    blocks = -(-n // width)
    if blocks <= k:
        return d.topk(k, dim=1, largest=False).values[:, -1]
    if blocks * width != n:
        d = torch.nn.functional.pad(d, (0, blocks * width - n), value=float("inf"))
    d = d.view(d.shape[0], blocks, width)
    best = d.amin(2).topk(k, dim=1, largest=False).indices
    candidates = d.gather(1, best.unsqueeze(-1).expand(-1, -1, width)).reshape(d.shape[0], -1)
    return candidates.topk(k, dim=1, largest=False).values[:, -1]


class StateEntropyReward:
    """The normalised intrinsic reward of a batch of states against reference states."""

    def __init__(self, k: int = 5, c: float = 1.0):
        self.k = k
        self.c = c
        self.stats = RunningMeanStd(())

    def raw(self, states: Tensor, refs: Tensor) -> Tensor:
        return torch.log(self.c + kth_neighbour_distance(states, refs, self.k))

    def __call__(self, states: Tensor, refs: Tensor) -> Tensor:
        """r_int of ``states`` [B, D] among ``refs`` [N, D], divided by the running std of r_int
        (which this batch updates first)."""
        with torch.no_grad():
            r = self.raw(states, refs)
            self.stats.update(r)
            return r / self.std

    @property
    def std(self) -> float:
        return max(float(self.stats.var), 1e-12) ** 0.5
