"""Reward-fit methods as plug-ins (reward_service.fit_methods): the package's own are found by the
registry and keep their flat keys, and a method written as one file outside the tree, loaded
through ``reward_service.extensions``, runs inside the real fit with its settings from
``reward_service.fit_methods.<name>``."""

from __future__ import annotations

import dataclasses
import textwrap

import numpy as np
import pytest
import torch

from pbrl.config import ConfigError, from_dict
from pbrl.nets.reward import RewardEnsemble
from reward_service import fit_methods
from reward_service.config import RewardServiceConfig
from reward_service.fit_methods.rime import RimeConfig, WarmStartConfig
from reward_service.fit_methods.surf import SurfConfig
from reward_service.training import PairData, fit

torch.set_num_threads(1)

OBS, ACT, H = 4, 1, 10

# A method that pulls the reward's outputs towards 0: weight × the mean square of r̂ over each
# minibatch's steps (summed over members, as the BT term is). It counts its calls and reports them.
L2_REWARDS = '''
from dataclasses import dataclass

import torch

from pbrl.config import ConfigError
from reward_service.fit_methods import FitMethod, register


@dataclass
class L2Config:
    weight: float = 0.1


@dataclass
class L2Metrics:
    minibatches: int = 0
    last_penalty: float = float("nan")

    def published(self):
        return {"l2_rewards_minibatches": self.minibatches}


@register("l2_rewards")
class L2Rewards(FitMethod):
    Config = L2Config
    Metrics = L2Metrics

    def __init__(self, settings, cfg, labels, given, rng):
        super().__init__(settings, cfg, labels, given, rng)
        self.calls, self.penalty = 0, float("nan")

    @classmethod
    def check(cls, settings, cfg):
        if settings.weight < 0:
            raise ConfigError(f"reward_service.fit_methods.l2_rewards.weight must be >= 0, not {settings.weight}")

    def minibatch_loss(self, net, batch):
        steps = torch.cat([batch.left, batch.right], dim=1)             # [K, 2b, H, D]: member k's
        r = net.raw(steps.reshape(net.members, -1, steps.shape[-1]))    # [K, 2b·H]
        penalty = (r ** 2).mean(1).sum()
        self.calls += 1
        self.penalty = penalty.item()
        return self.settings.weight * penalty

    def metrics(self):
        return L2Metrics(self.calls, self.penalty)
'''


@pytest.fixture(scope="module")
def l2_rewards(tmp_path_factory) -> str:
    """The toy method's file (one per test run: a method registers once per process)."""
    path = tmp_path_factory.mktemp("extension") / "l2_rewards.py"
    path.write_text(textwrap.dedent(L2_REWARDS))
    return str(path)


def linear_pairs(n: int, seed: int) -> PairData:
    rng = np.random.default_rng(seed)
    segs = rng.standard_normal((2 * n, H, OBS + ACT)).astype(np.float32)
    ret = segs[..., :OBS].sum((1, 2))
    return PairData(segs[:n], segs[n:], (ret[:n] > ret[n:]).astype(np.float32), np.zeros(n, bool))


def mean_square_reward(model: RewardEnsemble, data: PairData) -> float:
    with torch.no_grad():
        return float((model.raw(torch.from_numpy(data.left.reshape(-1, OBS + ACT))) ** 2).mean())


def test_the_package_methods_are_registered_and_their_settings_are_the_flat_keys():
    registered = fit_methods.registered()
    assert {"surf", "rime", "rime_warm_start"} <= set(registered)
    keys = {f.name for f in dataclasses.fields(RewardServiceConfig)}
    for config in (SurfConfig, RimeConfig, WarmStartConfig):
        assert {f.name for f in dataclasses.fields(config)} <= keys
    cfg = from_dict(RewardServiceConfig, {"surf": True, "surf_ratio": 2, "rime": "true"}, "reward_service")
    assert fit_methods.settings_of(registered["surf"], cfg) == SurfConfig(surf=True, surf_ratio=2)
    assert fit_methods.settings_of(registered["rime"], cfg).rime is True
    with pytest.raises(ConfigError, match="'surf' is set by its own keys"):
        RewardServiceConfig(fit_methods={"surf": {}})


def test_a_method_from_one_file_outside_the_tree_runs_in_the_fit_with_its_settings(l2_rewards):
    data = linear_pairs(48, seed=0)
    base = dict(hidden_sizes=[16], epochs=5, minibatch_size=16, lr=1e-2, extensions=[l2_rewards])
    plain = RewardServiceConfig(**base)
    assert "l2_rewards" in fit_methods.registered()       # the config's extensions registered it
    results = {}
    for weight in (None, 0.0, 1.0):
        cfg = plain if weight is None else RewardServiceConfig(**base, fit_methods={"l2_rewards": {"weight": weight}})
        results[weight] = fit(RewardEnsemble(OBS, ACT, 2, [16]), data, cfg, np.random.default_rng(3))
    # named in fit_methods it runs, once per minibatch, and its metrics land in the FitResult and
    # among the service's published metrics; not named, it does not run
    assert "l2_rewards" not in results[None].method_metrics
    assert results[None].metrics_of("l2_rewards").minibatches == 0
    on = results[1.0].metrics_of("l2_rewards")
    assert on.minibatches == 5 * 3 and np.isfinite(on.last_penalty)                  # epochs × batches
    assert fit_methods.published(results[1.0])["l2_rewards_minibatches"] == 15
    assert fit_methods.published(None)["l2_rewards_minibatches"] == 0
    # weight 0 leaves the fit as it was; weight 1 pulls the rewards towards 0, the BT fit still fits
    for a, b in zip(results[None].model.parameters(), results[0.0].model.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert results[1.0].train_loss != results[None].train_loss
    shrunk = mean_square_reward(results[1.0].model, data) / mean_square_reward(results[None].model, data)
    assert shrunk < 0.75, shrunk                                             # measured: 0.57
    assert results[1.0].train_accuracy > 0.8


def test_a_methods_name_and_settings_are_checked_by_the_config(l2_rewards):
    with pytest.raises(ConfigError, match="no fit method 'l2_reward'; the registered ones are .*l2_rewards"):
        RewardServiceConfig(extensions=[l2_rewards], fit_methods={"l2_reward": {}})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) wieght in reward_service.fit_methods.l2_rewards"):
        RewardServiceConfig(extensions=[l2_rewards], fit_methods={"l2_rewards": {"wieght": 1.0}})
    with pytest.raises(ConfigError, match="l2_rewards.weight must be >= 0"):
        RewardServiceConfig(extensions=[l2_rewards], fit_methods={"l2_rewards": {"weight": -1.0}})
    with pytest.raises(ConfigError, match="fit_methods.l2_rewards must be a mapping"):
        RewardServiceConfig(extensions=[l2_rewards], fit_methods={"l2_rewards": 1.0})
