"""The fused SAC update against SAC written plainly here: separate critic modules, torchrl's own
TanhNormal for the log-probabilities, one loss at a time (CleanRL's shape, torchrl SACLoss's
definitions). Same parameters, same batch, same noise: same losses and gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import TanhNormal

from learner.config import LearnerConfig, SACConfig
from learner.sac import SAC
from pbrl.config import ConfigError
from pbrl.nets.policy import PolicySpec

SPEC = PolicySpec("sac", obs_dim=5, act_dim=3, hidden=[32, 32], action_low=[-1.0, -2.0, 0.0],
                  action_high=[1.0, 2.0, 0.5])


def _plain_critic(sac: SAC, i: int, params) -> nn.Sequential:
    n_layers = len(sac.critics.weights)
    layers = []
    for k in range(n_layers):
        w, b = params[k][i], params[n_layers + k][i]
        lin = nn.Linear(w.shape[0], w.shape[1])
        with torch.no_grad():
            lin.weight.copy_(w.T)
            lin.bias.copy_(b[0])
        layers += [lin, nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def _batch(rng, n=64) -> TensorDict:
    def t(*shape):
        return torch.as_tensor(rng.standard_normal(shape), dtype=torch.float32)
    low, high = torch.tensor(SPEC.action_low), torch.tensor(SPEC.action_high)
    return TensorDict({
        "observation": t(n, 5), "action": low + (high - low) * torch.rand(n, 3),
        "next": {"observation": t(n, 5), "reward": t(n, 1),
                 "terminated": torch.as_tensor(rng.random((n, 1)) < 0.2)},
    }, batch_size=[n])


def _plain_sac_grads(sac: SAC, batch: TensorDict, noise: torch.Tensor, gamma: float):
    """Losses and gradients (by parameter name) of SAC on ``batch``, computed one part at a time."""
    actor = sac.actor_net
    critics = [_plain_critic(sac, i, sac.critics.params()) for i in range(2)]
    targets = [_plain_critic(sac, i, sac.target) for i in range(2)]
    log_alpha = sac.log_alpha.detach().clone().requires_grad_(True)
    low, high = torch.tensor(SPEC.action_low), torch.tensor(SPEC.action_high)
    obs, act = batch["observation"], batch["action"]
    nxt, r = batch["next", "observation"], batch["next", "reward"].squeeze(-1)
    term = batch["next", "terminated"].squeeze(-1).float()
    n = obs.shape[0]

    def policy(o, eps):
        loc, scale = actor(o)
        u = loc + scale * eps
        a = low + (high - low) * (torch.tanh(u) + 1) / 2
        return a, TanhNormal(loc, scale, low=low, high=high).log_prob(a)

    alpha = log_alpha.exp().detach()
    with torch.no_grad():
        a2, lp2 = policy(nxt, noise[n:])
        q_next = torch.min(*[q(torch.cat([nxt, a2], -1)).squeeze(-1) for q in targets])
        y = r + gamma * (1 - term) * (q_next - alpha * lp2)
    critic_loss = sum(((q(torch.cat([obs, act], -1)).squeeze(-1) - y) ** 2).mean() for q in critics)
    critic_grads = torch.autograd.grad(critic_loss, [p for q in critics for p in q.parameters()])

    pi, lp = policy(obs, noise[:n])
    for q in critics:
        q.requires_grad_(False)
    q_pi = torch.min(*[q(torch.cat([obs, pi], -1)).squeeze(-1) for q in critics])
    actor_loss = (alpha * lp - q_pi).mean()
    actor_grads = torch.autograd.grad(actor_loss, list(actor.parameters()))
    alpha_loss = (-log_alpha * (lp.detach() + sac.target_entropy)).mean()
    (alpha_grad,) = torch.autograd.grad(alpha_loss, [log_alpha])
    return {"critic": critic_loss, "actor": actor_loss, "alpha": alpha_loss}, critic_grads, actor_grads, alpha_grad


def _stacked(grads_of_layers, n_layers: int):
    """The plain critics' per-module grads ([W, b] × layers × 2 critics) in the stacked layout."""
    per_critic = [grads_of_layers[i * 2 * n_layers:(i + 1) * 2 * n_layers] for i in range(2)]
    weights = [torch.stack([per_critic[i][2 * k].T for i in range(2)]) for k in range(n_layers)]
    biases = [torch.stack([per_critic[i][2 * k + 1][None] for i in range(2)]) for k in range(n_layers)]
    return weights + biases


@pytest.mark.parametrize("compiled", [False, True])
def test_fused_update_has_the_plain_losses_and_gradients(compiled):
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    sac = SAC(SPEC, SACConfig(hidden=[32, 32], batch_size=64, alpha_init=0.3, compile=compiled), 0)
    with torch.no_grad():  # targets apart from the live critics, as after some updates
        for t in sac.target:
            t.add_(0.05 * torch.randn_like(t))
    batch = _batch(rng)
    noise = torch.randn(128, 3, generator=torch.Generator().manual_seed(1))
    losses, critic_grads, actor_grads, alpha_grad = _plain_sac_grads(sac, batch, noise, sac.cfg.gamma)

    out = sac._losses(sac.actor_net, sac.critics, sac.target, sac.log_alpha, batch["observation"],
                      batch["action"], batch["next", "reward"].reshape(-1), batch["next", "observation"],
                      batch["next", "terminated"].reshape(-1).float(), noise, sac.half_range, sac.centre,
                      sac.cfg.gamma, sac.target_entropy)
    sac.optimizer.zero_grad()
    out["loss"].backward()
    for name in ("critic", "actor", "alpha"):
        torch.testing.assert_close(out[f"loss/{name}"], losses[name].detach(), rtol=1e-5, atol=1e-5)
    assert math.isclose(float(out["alpha"]), 0.3, rel_tol=1e-6)
    n_layers = len(sac.critics.weights)
    for got, want in zip(sac.critics.params(), _stacked(critic_grads, n_layers)):
        torch.testing.assert_close(got.grad, want, rtol=1e-4, atol=1e-5)
    for got, want in zip(sac.policy.parameters(), actor_grads):
        torch.testing.assert_close(got.grad, want, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(sac.log_alpha.grad, alpha_grad, rtol=1e-5, atol=1e-6)


def test_an_update_moves_targets_by_tau_and_reports_without_reading_the_device():
    rng = np.random.default_rng(1)
    sac = SAC(SPEC, SACConfig(hidden=[32, 32], batch_size=32, learning_starts=0, tau=0.1), 0)
    sac.add(_batch(rng, 200).set("env_reward", torch.zeros(200)))
    before = [t.clone() for t in sac.target]
    out = sac.update()
    assert all(isinstance(v, torch.Tensor) for v in out.values())  # floats only when reported
    for b, t, live in zip(before, sac.target, sac.critics.params()):
        torch.testing.assert_close(t, 0.9 * b + 0.1 * live.detach())
    assert sac.updates == 1


@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_sac_runs_on_the_named_device(device):
    rng = np.random.default_rng(2)
    sac = SAC(SPEC, SACConfig(hidden=[16, 16], batch_size=16), 0, device=device)
    expected = "cuda" if device == "auto" and torch.cuda.is_available() else "cpu"
    sac.add(_batch(rng, 100))
    sac.update()
    assert sac.device.type == expected
    assert sac.buffer.storage["observation"].device.type == expected
    assert all(p.device.type == expected for p in sac.policy.parameters())


def test_a_device_name_pbrl_cannot_use_is_refused_with_the_reason():
    with pytest.raises(ConfigError, match="learner.device 'gpu' must be auto, cpu, cuda or cuda:N"):
        LearnerConfig(device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA device"):
            SAC(SPEC, SACConfig(hidden=[16, 16]), 0, device="cuda")
