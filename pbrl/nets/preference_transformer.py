"""The Preference Transformer (Kim et al. 2023) as a reward model: an ensemble of M members, each
a causal transformer over a segment's (s_t, a_t) tokens with a preference-attention layer on top.

Per member, for a segment σ of L steps (inputs standardised with ``in_mean``/``in_std`` as the MLP
ensemble's are):

    h_t = CausalTransformer(W_in x_t + p_t)            p_t: a learned embedding of the position t in the window
    (q_t, k_t, r̂_t) = W_out LayerNorm(h_t)            r̂_t: the step's non-Markovian reward (sees x_0..x_t)
    z_i = Σ_t softmax_t(q_i·k_t / √d) r̂_t              preference attention over the whole segment
    S(σ) = (1/L) Σ_i z_i                                the segment score the Bradley-Terry model compares

One token per step carries (s_t, a_t) together; the authors' code interleaves an action token and a
state token per step and reads the state token's output, which under the causal mask sees the same
(s_≤t, a_≤t). Dropout is off (the authors' 0.1 is for their larger nets and data sets; the fits here
are small and the tests need them deterministic).

:meth:`~PreferenceTransformerEnsemble.segment_returns` is S(σ) per member (named as the MLP
ensemble's segment returns, which it stands in for in reward_service.training's fit, scoring and
acquisition); :meth:`~PreferenceTransformerEnsemble.step_rewards` is r̂_t. A step's reward for a
data set (relabeling transitions for offline RL) needs its context: :func:`episode_windows` finds,
for each step, the up to L steps of its episode that end at it, and :func:`window_rewards` runs
each window and takes r̂ at its last position, as the authors' relabeling does (their
``label_mode="last"`` on the "value" output, not the attention-weighted one): r̂_t is causal, the
reward of that step given what came before it, while z_t mixes the rewards of other steps of the
window by attention. A window at an episode's start is shorter (positions 0..k-1, as the authors'
left padding with a mask computes). The served reward is normalised as the MLP ensemble's is,
(raw - norm_mean) / norm_std, the normaliser travelling in the snapshot.

A reward model kind (pbrl.nets.reward_models), registered as reward_service.model "transformer",
snapshot kind "preference_transformer_ensemble": offline refits only.
"""

from __future__ import annotations

import contextlib
import hashlib
import math

import numpy as np
import torch
from torch import Tensor, nn

from pbrl.nets.reward_models import RewardModel, register

SPEC_KIND = "preference_transformer_ensemble"
WINDOW_BATCH = 2048   # windows per forward pass of a relabel


class PreferenceTransformer(nn.Module):
    """One member: a causal transformer encoder, then the preference-attention layer.

    ``max_length`` bounds the segments (and relabel windows) it takes: positions are learned."""

    def __init__(self, input_dim: int, embed_dim: int, layers: int, heads: int, max_length: int):
        super().__init__()
        self.embed_dim = embed_dim
        self.max_length = max_length
        self.embed = nn.Linear(input_dim, embed_dim)
        self.position = nn.Embedding(max_length, embed_dim)
        layer = nn.TransformerEncoderLayer(embed_dim, heads, dim_feedforward=4 * embed_dim, dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(embed_dim)
        self.head = nn.Linear(embed_dim, 2 * embed_dim + 1)   # q_t, k_t and r̂_t of each step

    def forward(self, x: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """x: [B, L, D] standardised inputs; mask [B, L] bool (True on a segment's steps, which
        come first; None: all). Returns (r̂ [B, L], S [B], preference attention [B, L, L])."""
        length = x.shape[1]
        if length > self.max_length:
            raise ValueError(f"a segment of {length} steps is longer than this Preference Transformer's "
                             f"max_length {self.max_length} (the segment length it was built for)")
        h = self.embed(x) + self.position.weight[:length]
        causal = nn.Transformer.generate_square_subsequent_mask(length, device=x.device, dtype=h.dtype)
        h = self.norm(self.encoder(h, mask=causal, is_causal=True))
        q, k, reward = self.head(h).split([self.embed_dim, self.embed_dim, 1], dim=-1)
        reward = reward.squeeze(-1)
        logits = q @ k.transpose(-1, -2) / math.sqrt(self.embed_dim)
        if mask is not None:   # steps past a crop's end are neither attended to nor averaged
            logits = logits.masked_fill(~mask[:, None, :], -math.inf)
        weights = torch.softmax(logits, dim=-1)
        z = (weights @ reward.unsqueeze(-1)).squeeze(-1)
        if mask is None:
            score = z.mean(-1)
        else:
            m = mask.to(z.dtype)
            score = (z * m).sum(-1) / m.sum(-1).clamp_min(1.0)
        return reward, score, weights


@register("transformer", SPEC_KIND)
class PreferenceTransformerEnsemble(RewardModel):
    """M Preference Transformer members; ensemble mean and std as :class:`~pbrl.nets.reward.RewardEnsemble`.

    ``obs_dim``/``act_dim`` are the flattened per-step sizes; ``state_only`` drops the action
    from the tokens; ``max_length`` is the longest segment (the labelled segments' length)."""

    def __init__(self, obs_dim: int, act_dim: int = 0, members: int = 3, embed_dim: int = 32,
                 layers: int = 1, heads: int = 4, max_length: int = 50, state_only: bool = False,
                 generator: torch.Generator | None = None):
        if obs_dim < 1 or members < 1 or act_dim < 0 or embed_dim < 1 or layers < 1 or heads < 1 \
                or max_length < 1 or embed_dim % heads:
            raise ValueError(f"bad Preference Transformer shape: obs_dim={obs_dim} act_dim={act_dim} "
                             f"members={members} embed_dim={embed_dim} layers={layers} heads={heads} "
                             f"max_length={max_length} (embed_dim must be a multiple of heads)")
        if not state_only and act_dim == 0:
            raise ValueError("a state-action reward net needs act_dim >= 1; use state_only=True for r̂(s)")
        super().__init__(obs_dim, act_dim, members, state_only)
        self.embed_dim = int(embed_dim)
        self.layers = int(layers)
        self.heads = int(heads)
        self.max_length = int(max_length)
        # nn's layers initialise from the global generator: seed it from ``generator`` for the build
        seed = None if generator is None else int(torch.randint(2**62, (1,), generator=generator))
        with torch.random.fork_rng(devices=[]) if seed is not None else contextlib.nullcontext():
            if seed is not None:
                torch.manual_seed(seed)
            self.nets = nn.ModuleList(
                PreferenceTransformer(self.input_dim, self.embed_dim, self.layers, self.heads, self.max_length)
                for _ in range(self.members))

    # ------------------------------------------------------------------ description

    def spec(self) -> dict:
        return {"kind": SPEC_KIND, "members": self.members, "obs_dim": self.obs_dim,
                "act_dim": self.act_dim, "embed_dim": self.embed_dim, "layers": self.layers,
                "heads": self.heads, "max_length": self.max_length, "state_only": self.state_only}

    @classmethod
    def from_spec(cls, spec: dict, generator: torch.Generator | None = None) -> "PreferenceTransformerEnsemble":
        return cls(spec["obs_dim"], spec["act_dim"], spec["members"], spec["embed_dim"], spec["layers"],
                   spec["heads"], spec["max_length"], spec["state_only"], generator=generator)

    @classmethod
    def from_config(cls, cfg, obs_dim: int, act_dim: int, segment_length: int,
                    generator: torch.Generator | None = None) -> "PreferenceTransformerEnsemble":
        """ensemble_size members of the transformer_* sizes, for segments of up to ``segment_length`` steps."""
        return cls(obs_dim, act_dim, cfg.ensemble_size, cfg.transformer_embed_dim, cfg.transformer_layers,
                   cfg.transformer_heads, segment_length, cfg.state_only, generator=generator)

    # ------------------------------------------------------------------ evaluation

    def _members(self, x: Tensor, mask: Tensor | None) -> list[tuple[Tensor, Tensor, Tensor]]:
        """Each member's (r̂, S, attention) of x [N, L, D] (shared) or [K, N, L, D] (member k sees
        x[k]), mask [N, L] or [K, N, L]; on the model's device."""
        x = (x.to(self.device) - self.in_mean) / self.in_std
        if mask is not None:
            mask = mask.to(self.device)
        out = []
        for k, net in enumerate(self.nets):
            xk = x if x.dim() == 3 else x[k]
            mk = mask if mask is None or mask.dim() == 2 else mask[k]
            out.append(net(xk, mk))
        return out

    def step_rewards(self, x: Tensor) -> Tensor:
        """Raw r̂_t of segments, each step's given the steps before it in its segment.
        x: [N, L, input_dim] or [K, N, L, input_dim] -> [K, N, L]."""
        return torch.stack([r for r, _, _ in self._members(x, None)])

    def segment_returns(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """Segment scores S(σ) per member: x [N, L, input_dim] or [K, N, L, input_dim] -> [K, N];
        ``mask`` ([N, L] or [K, N, L] bool, True on each segment's steps, which come first, as
        reward_service.training.crop_pairs makes them) limits each to its own steps."""
        return torch.stack([s for _, s, _ in self._members(x, mask)])

    def preference_attention(self, x: Tensor) -> Tensor:
        """The preference-attention weights softmax_t(q_i·k_t/√d): x [N, L, input_dim] ->
        [K, N, L, L] (row i: how much each step t weighs in z_i); which steps decided a preference."""
        return torch.stack([w for _, _, w in self._members(x, None)])


# ---------------------------------------------------------------------- relabeling by episode windows

def episode_key(source_id: str, incarnation: int, env_index: int, episode_ids: np.ndarray) -> np.ndarray:
    """int64 keys [T] naming each step's episode across a run: one actor process incarnation's
    environment's episode id (episode ids count from 0 again in a restarted actor). A 63-bit hash,
    so that chunks can be keyed one at a time."""
    ids = np.asarray(episode_ids, np.int64)
    out = np.empty(len(ids), np.int64)
    for value in np.unique(ids):
        digest = hashlib.blake2b(f"{source_id}/{incarnation}/{env_index}/{int(value)}".encode(), digest_size=8)
        out[ids == value] = int.from_bytes(digest.digest(), "little") >> 1
    return out


def episode_windows(episode: np.ndarray, step: np.ndarray, length: int) -> np.ndarray:
    """For N steps in any order, given each one's episode key [N] and step index within the episode
    [N]: the rows [N, length] of the window of up to ``length`` steps of its episode that ends at it,
    oldest first, -1 on the left where the window would reach before the episode's first step or
    across a step missing from the data (a window never spans a gap)."""
    episode = np.asarray(episode, np.int64)
    step = np.asarray(step, np.int64)
    n = len(episode)
    if n == 0:
        return np.zeros((0, length), np.int64)
    order = np.lexsort((step, episode))
    e, s = episode[order], step[order]
    run_starts = np.ones(n, bool)
    run_starts[1:] = (e[1:] != e[:-1]) | (s[1:] != s[:-1] + 1)
    first = np.maximum.accumulate(np.where(run_starts, np.arange(n), 0))   # each step's run's first position
    at = np.arange(n)[:, None] + np.arange(1 - length, 1)[None, :]       # sorted positions
    windows_sorted = np.where(at >= first[:, None], order[np.clip(at, 0, None)], -1)
    windows = np.empty_like(windows_sorted)
    windows[order] = windows_sorted
    return windows


def window_rewards(model: PreferenceTransformerEnsemble, inputs: Tensor, windows: np.ndarray,
                   normalised: bool = True) -> Tensor:
    """Each member's reward of the last step of each window: inputs [N, input_dim] (the steps),
    windows [W, L] rows into them (:func:`episode_windows`, -1 padding on the left) -> [K, W] on
    the model's device, normalised (``normalised``) or raw. Windows are run at their own length,
    so a short one at an episode's start sees positions 0..k-1, as in training."""
    out = torch.empty(model.members, len(windows), device=model.device)
    lengths = (windows >= 0).sum(1)
    for k in np.unique(lengths):
        rows = np.flatnonzero(lengths == k)
        for b in range(0, len(rows), WINDOW_BATCH):
            part = rows[b:b + WINDOW_BATCH]
            idx = torch.from_numpy(windows[part][:, windows.shape[1] - k:])
            with torch.no_grad():
                out[:, torch.from_numpy(part).to(model.device)] = model.step_rewards(inputs[idx])[:, :, -1]
    if normalised:
        out.sub_(model.norm_mean).div_(model.norm_std)
    return out
