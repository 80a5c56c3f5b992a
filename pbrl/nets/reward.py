"""The reward network every role shares: an ensemble of K MLPs r̂(s,a) (or r̂(s)).

The reward service trains it; the learner rebuilds it from a ``RewardModelSnapshot`` and evaluates
it locally:

    model = RewardEnsemble.from_snapshot(snapshot)
    members, mean, std = model.predict(obs, act)     # [K, B], [B], [B], normalised

Served reward = (raw - norm_mean) / norm_std, with the normaliser carried by the snapshot (it is
part of the model version). ``std`` is the population std across the K members.

The members' weights are stacked ([K, fan_in, fan_out]), so one batched matmul per layer evaluates
every member; each member still has its own parameters, initialisation and (under Adam) optimiser
state. Observations and actions of any shape are flattened per step; inputs are standardised with
``in_mean``/``in_std`` buffers that travel with the weights.

The model computes on the device it was moved to (``model.to(device)``); inputs may come as numpy
or tensors on any device and are moved once per call. :meth:`~RewardEnsemble.predict` hands its
results back on the inputs' device (the CPU for numpy), :meth:`~RewardEnsemble.raw` and
:meth:`~RewardEnsemble.segment_returns` on the model's. Snapshots are always CPU tensors, whatever
device wrote them. Without gradients (``torch.no_grad``) :meth:`~RewardEnsemble.raw` takes an
evaluation path that allocates nothing per row block on the CPU (see :meth:`_evaluate`).

A reward model kind (pbrl.nets.reward_models), registered as reward_service.model "mlp", snapshot
kind "mlp_ensemble": the only kind the bus carries.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from pbrl.nets.reward_models import RewardModel, register

SPEC_KIND = "mlp_ensemble"
LEAKY_SLOPE = 0.01  # Christiano et al. 2017: leaky ReLU, alpha 0.01
CPU_BLOCK_ROWS = 2048  # rows per block of a CPU evaluation: its intermediates stay in the cache and
                       # in one reused workspace (a fresh 10,000-row intermediate costs page faults)


@register("mlp", SPEC_KIND)
class RewardEnsemble(RewardModel):
    """K independent MLP reward nets evaluated together.

    ``obs_dim``/``act_dim`` are the flattened per-step sizes; ``state_only`` drops the action
    from the input (r̂(s))."""

    def __init__(self, obs_dim: int, act_dim: int = 0, members: int = 3,
                 hidden: tuple[int, ...] | list[int] = (64, 64), state_only: bool = False,
                 generator: torch.Generator | None = None):
        if obs_dim < 1 or members < 1 or act_dim < 0 or any(h < 1 for h in hidden):
            raise ValueError(f"bad ensemble shape: obs_dim={obs_dim} act_dim={act_dim} "
                             f"members={members} hidden={list(hidden)}")
        if not state_only and act_dim == 0:
            raise ValueError("a state-action reward net needs act_dim >= 1; use state_only=True for r̂(s)")
        super().__init__(obs_dim, act_dim, members, state_only)
        self.hidden = [int(h) for h in hidden]
        sizes = [self.input_dim, *self.hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per member
            w = torch.empty(self.members, fan_in, fan_out).uniform_(-bound, bound, generator=generator)
            b = torch.empty(self.members, 1, fan_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        self._workspace: Tensor | None = None   # the CPU evaluation's reused intermediates

    def __getstate__(self):  # copies (deepcopy, pickle) do not carry the workspace
        state = self.__dict__.copy()
        state["_workspace"] = None
        return state

    # ------------------------------------------------------------------ description

    def spec(self) -> dict:
        return {"kind": SPEC_KIND, "members": self.members, "obs_dim": self.obs_dim,
                "act_dim": self.act_dim, "hidden": self.hidden, "state_only": self.state_only,
                "activation": "leaky_relu"}

    @classmethod
    def from_spec(cls, spec: dict, generator: torch.Generator | None = None) -> "RewardEnsemble":
        return cls(spec["obs_dim"], spec["act_dim"], spec["members"], spec["hidden"], spec["state_only"],
                   generator=generator)

    @classmethod
    def from_config(cls, cfg, obs_dim: int, act_dim: int, segment_length: int,
                    generator: torch.Generator | None = None) -> "RewardEnsemble":
        """ensemble_size members of hidden_sizes (any segment length)."""
        return cls(obs_dim, act_dim, cfg.ensemble_size, cfg.hidden_sizes, cfg.state_only, generator=generator)

    # ------------------------------------------------------------------ evaluation

    def raw(self, x: Tensor) -> Tensor:
        """Unnormalised rewards on the model's device. x: [M, input_dim] (every member sees the same
        inputs) or [K, M, input_dim] (member k sees x[k]), on any device -> [K, M]."""
        x = x.to(self.device)
        if x.dim() == 2 and not torch.is_grad_enabled():
            return self._evaluate(x)
        x = (x - self.in_mean) / self.in_std
        n_layers = len(self.weights)
        if x.dim() == 2:  # shared inputs: one GEMM for the first layer of every member
            w0 = self.weights[0]
            h = (x @ w0.permute(1, 0, 2).reshape(self.input_dim, -1)).reshape(x.shape[0], self.members, w0.shape[2])
            h = h.permute(1, 0, 2) + self.biases[0]
        else:
            h = torch.baddbmm(self.biases[0], x, self.weights[0])
        for i in range(1, n_layers):
            h = torch.baddbmm(self.biases[i], nn.functional.leaky_relu(h, LEAKY_SLOPE), self.weights[i])
        return h.squeeze(-1)

    def _evaluate(self, x: Tensor, out: Tensor | None = None) -> Tensor:
        """:meth:`raw` of shared inputs x [M, input_dim] (on the model's device) without gradients,
        into ``out`` [K, M] when given.

        Every layer's output is kept as [rows, K*H] (the members' units side by side), so that
        the first layer of every member is one GEMM, [M, D+1] x [D+1, K*H] (the inputs carry a
        column of ones, the weights the biases as their last row), each hidden layer after it one
        batched matmul over the members (bias fused) written in place into that layout, and the
        output layer one GEMM against the block-diagonal [K*H, K] of the members' output weights.
        Activations are in place. On the CPU the rows go in blocks of CPU_BLOCK_ROWS through one
        workspace kept between calls, so a call allocates only its result; on a GPU the whole
        batch goes at once."""
        K, M = self.members, x.shape[0]
        if out is None:
            out = torch.empty(K, M, device=x.device)
        if M == 0:
            return out
        D = self.input_dim
        w0 = torch.cat([self.weights[0], self.biases[0]], 1).permute(1, 0, 2).reshape(D + 1, -1)
        if self.hidden:
            w_out = torch.block_diag(*self.weights[-1].unbind(0))   # [K*H, K]
            b_out = self.biases[-1].reshape(K)
        block = M if x.device.type != "cpu" else min(M, CPU_BLOCK_ROWS)
        ws = self._take_workspace(sum(math.prod(s) for s in self._block_shapes(block)), x.device)
        try:
            bufs = None
            for r in range(0, M, block):
                c = min(block, M - r)
                if bufs is None or c != block:
                    bufs = self._blocks(ws, self._block_shapes(c), x.device)
                xa = bufs[0]                                                   # [c, D+1]
                torch.sub(x[r:r + c], self.in_mean, out=xa[:, :D]).div_(self.in_std)
                xa[:, D].fill_(1.0)
                h = torch.mm(xa, w0, out=bufs[1])                              # [c, K*H] (no hidden: [c, K])
                for i in range(1, len(self.weights) - 1):
                    nn.functional.leaky_relu_(h, LEAKY_SLOPE)
                    nxt = bufs[i + 1]
                    torch.baddbmm(self.biases[i], h.view(c, K, -1).transpose(0, 1), self.weights[i],
                                  out=nxt.view(c, K, -1).transpose(0, 1))
                    h = nxt
                if self.hidden:
                    nn.functional.leaky_relu_(h, LEAKY_SLOPE)
                    h = torch.addmm(b_out, h, w_out, out=bufs[-1])             # [c, K]
                out[:, r:r + c] = h.t()
        finally:
            if ws is not None:
                self._workspace = ws
        return out

    def _block_shapes(self, rows: int) -> list[tuple[int, ...]]:
        """The buffers of a block of ``rows`` inputs: the inputs with their ones [rows, D+1], each
        layer's output [rows, K*H_i], the last [rows, K]."""
        return [(rows, self.input_dim + 1)] + [(rows, self.members * h) for h in [*self.hidden, 1]]

    @staticmethod
    def _blocks(ws: Tensor | None, shapes: list[tuple[int, ...]], device) -> list[Tensor]:
        """Buffers of these shapes: consecutive views of ``ws`` when given, else new tensors."""
        if ws is None:
            return [torch.empty(shape, device=device) for shape in shapes]
        out, at = [], 0
        for shape in shapes:
            n = math.prod(shape)
            out.append(ws[at:at + n].view(shape))
            at += n
        return out

    def _take_workspace(self, size: int, device: torch.device) -> Tensor | None:
        """The CPU evaluation's workspace of at least ``size`` floats, kept between calls (None on a
        GPU, whose allocator caches). It is taken out of the model while in use, so that a second
        thread evaluating at the same time makes its own."""
        if device.type != "cpu":
            return None
        ws, self._workspace = self._workspace, None
        if ws is None or ws.numel() < size:
            with torch.inference_mode(False):   # usable outside inference mode too
                ws = torch.empty(size, device=device)
        return ws

    def step_rewards(self, x: Tensor) -> Tensor:
        """Raw per-step rewards of segments. x: [N, H, input_dim] or [K, N, H, input_dim] -> [K, N, H]."""
        *lead, steps, dim = x.shape
        flat = x.reshape(*lead[:-1], lead[-1] * steps, dim)
        return self.raw(flat).reshape(self.members, lead[-1], steps)

    def segment_returns(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """Undiscounted raw returns. x: [N, H, input_dim] or [K, N, H, input_dim] -> [K, N];
        with ``mask`` ([N, H] or [K, N, H] bool) the sum over the steps where it is True."""
        per_step = self.step_rewards(x)
        if mask is not None:
            per_step = per_step * mask.to(per_step.dtype)
        return per_step.sum(-1)

    @torch.no_grad()
    def predict(self, obs, act=None) -> tuple[Tensor, Tensor, Tensor]:
        """Normalised rewards of a batch: obs [B, *obs_shape], act [B, *act_shape] (or None for a
        state-only model) -> (members [K, B], mean [B], std [B]), on the device the inputs came
        on (numpy: the CPU), whatever device the model computes on: one transfer each way."""
        x = self.inputs(obs, act)
        K, B = self.members, x.shape[0]
        result = torch.empty(K + 2, B, device=self.device)        # members, mean, std: one transfer back
        members, mean, std = result[:K], result[K], result[K + 1]
        self._evaluate(x.to(self.device), out=members)
        members.sub_(self.norm_mean).div_(self.norm_std)
        torch.mean(members, 0, out=mean)
        torch.mean((members - mean).square_(), 0, out=std).sqrt_()   # the population std
        result = result.to(x.device)
        return result[:K], result[K], result[K + 1]
