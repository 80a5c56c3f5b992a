"""Offline IPL and CPL (``pbrl offline policy LOG --algo ipl|cpl``): their losses against plain
references, the labeled pairs they read, the CLI's refusal of --reward, and what each learns on a
small offline Pendulum-v1 data set (a Minari data set, imported and labeled by a teacher)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from offline import policy as offline
from offline.policy import OfflinePolicyConfig


@pytest.fixture
def logged_run(tiny_run):
    """The log of a finished small Pendulum-v1 preference run (pbrl local)."""
    return tiny_run / "log.mcap"


def test_cpl_loss_is_the_biased_contrastive_probability_of_the_labels():
    # 3 pairs of 3-step segments; the right segment of pair 1 is a padded tail (its last step)
    lp = torch.tensor([[[-1.0, -2.0, -0.5], [-3.0, -1.0, -2.0]],
                       [[-0.2, -0.4, -0.1], [-2.5, -1.5, -9.0]],
                       [[-1.5, -1.0, -1.0], [-0.5, -0.5, -0.5]]])
    real = torch.ones(3, 2, 3, dtype=torch.bool)
    real[1, 1, 2] = False
    y = torch.tensor([1.0, 0.0, 0.5])          # P[left ≻ right]
    alpha, bias, gamma = 0.1, 0.5, 0.9

    def score(p, s):
        return sum(gamma ** t * alpha * lp[p, s, t].item() for t in range(3) if real[p, s, t])

    def nll(plus, minus):   # -log exp A+ / (exp A+ + exp λ A-)
        return -math.log(math.exp(plus) / (math.exp(plus) + math.exp(bias * minus)))

    expected = np.mean([nll(score(0, 0), score(0, 1)),
                        nll(score(1, 1), score(1, 0)),
                        0.5 * nll(score(2, 0), score(2, 1)) + 0.5 * nll(score(2, 1), score(2, 0))])
    got = offline.cpl_loss(lp, real, y, alpha, bias, gamma)
    assert got.item() == pytest.approx(expected, rel=1e-6)
    # λ = 1, γ = 1: plain Bradley–Terry on the summed log-probabilities
    sums = (lp * real).sum(-1) * alpha
    bt = torch.nn.functional.binary_cross_entropy_with_logits(sums[:, 0] - sums[:, 1], y)
    assert offline.cpl_loss(lp, real, y, alpha, 1.0, 1.0).item() == pytest.approx(bt.item(), rel=1e-6)


def _ipl_loss_module(cfg: OfflinePolicyConfig):
    from pbrl import envs
    from pbrl.nets.policy import build_policy, spec_for_env

    spec = spec_for_env(envs.make("Pendulum-v1"), "sac", cfg.hidden)
    policy = build_policy(spec)
    return offline.iql_loss(cfg, spec, policy, torch.device("cpu")), policy


def test_ipl_implied_reward_and_its_bradley_terry_loss_match_a_plain_reference():
    torch.manual_seed(0)
    cfg = OfflinePolicyConfig(algo="ipl", hidden=[16, 16], gamma=0.9, ipl_chi2=0.5)
    loss, policy = _ipl_loss_module(cfg)
    P, T = 4, 5
    obs, next_obs = torch.randn(P, 2, T, 3), torch.randn(P, 2, T, 3)
    action = torch.rand(P, 2, T, 1) * 3.8 - 1.9
    valid = torch.ones(P, 2, T, dtype=torch.bool)
    valid[0, 1, 3:] = False
    y = torch.tensor([1.0, 0.0, 0.5, 1.0])

    # the reference: each Q-network and V called as plain modules on their own parameters
    q_nets = []
    for params in loss.qvalue_network_params.unbind(0):
        with params.to_module(loss.qvalue_network):
            td = loss.qvalue_network(TensorDict({"observation": obs.reshape(-1, 3), "action": action.reshape(-1, 1)},
                                                batch_size=[P * 2 * T]))
        q_nets.append(td["state_action_value"].reshape(P, 2, T))
    with loss.value_network_params.to_module(loss.value_network):
        v_next = loss.value_network(TensorDict({"observation": next_obs.reshape(-1, 3)},
                                               batch_size=[P * 2 * T]))["state_value"].reshape(P, 2, T)
    limit = 1 / (0.5 * (1 - 0.9))
    expected = []
    for q in q_nets:
        r = q - 0.9 * v_next.clamp(-limit, limit)
        ret = (r * valid).sum(-1)
        p_left = torch.sigmoid(ret[:, 0] - ret[:, 1])
        expected.append(-(y * torch.log(p_left) + (1 - y) * torch.log(1 - p_left)).mean())
    expected = torch.stack(expected).mean()

    rewards = offline.implied_rewards(loss, cfg, obs.reshape(-1, 3), action.reshape(-1, 1), next_obs.reshape(-1, 3))
    assert rewards.shape == (2, P * 2 * T)
    got = offline.ipl_preference_loss(rewards.view(2, P, 2, T), valid, y)
    assert got.item() == pytest.approx(expected.item(), rel=1e-5)

    # only the Q-networks learn from the preferences: V(s') is a target, the policy is not in it
    got.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.qvalue_network_params.values(True, True))
    assert all(p.grad is None for p in loss.value_network_params.values(True, True))
    assert all(p.grad is None for p in policy.parameters())


def test_ipl_update_losses_cover_labeled_segments_and_logged_transitions():
    torch.manual_seed(0)
    cfg = OfflinePolicyConfig(algo="ipl", hidden=[16, 16])
    loss, _ = _ipl_loss_module(cfg)
    P, H, B = 3, 6, 8
    pairs = offline.LabeledPairs(torch.randn(P, 2, H, 3), torch.rand(P, 2, H, 1) * 3.8 - 1.9,
                                 torch.ones(P, 2, H, dtype=torch.bool), torch.tensor([1.0, 0.0, 1.0]),
                                 torch.zeros(P, dtype=torch.bool))
    batch = TensorDict({"observation": torch.randn(B, 3), "action": torch.rand(B, 1) * 3.8 - 1.9,
                        "next": {"observation": torch.randn(B, 3), "terminated": torch.zeros(B, 1, dtype=torch.bool)}},
                       batch_size=[B])
    out = offline.ipl_losses(loss, cfg, batch, pairs)
    assert set(out) == {"loss_preference", "loss_implied_reward", "loss_value", "loss_actor"}
    assert all(torch.isfinite(v) and v.ndim == 0 for v in out.values())
    # λ·r² over both kinds of data, half each (ipl_replay_weight 0.5), with s' the segment's next step
    obs, action, next_obs, valid = offline._segment_steps(pairs)
    r_seg = offline.implied_rewards(loss, cfg, obs.reshape(-1, 3), action.reshape(-1, 1), next_obs.reshape(-1, 3))
    r_log = offline.implied_rewards(loss, cfg, batch["observation"], batch["action"], batch["next", "observation"])
    assert r_seg.shape == (2, P * 2 * (H - 1))
    expected = cfg.ipl_chi2 * (0.5 * r_seg.square().mean() + 0.5 * r_log.square().mean())
    assert out["loss_implied_reward"].item() == pytest.approx(expected.item(), rel=1e-5)


def test_logged_pairs_are_the_accepted_labels_with_the_refits_held_out_split(logged_run):
    from pbrl.bus.schema import label_value
    from offline.reward import service_config
    from pbrl.log.labels import read_labels
    from reward_service.training import is_heldout

    pairs = offline.logged_pairs(str(logged_run))
    logged = read_labels(str(logged_run))
    fraction = service_config(str(logged_run), {}, "cpu").heldout_fraction
    answered = [qid for qid in logged.queries if qid in logged.choices
                and label_value(logged.choices[qid]) is not None]
    assert len(pairs) == len(answered) >= 50
    assert pairs.heldout.tolist() == [is_heldout(qid, fraction) for qid in answered]
    assert 0 < int(pairs.heldout.sum()) < len(pairs)
    first = logged.queries[answered[0]]
    from pbrl.bus.schema import unpack
    assert np.array_equal(pairs.obs[0, 1].numpy(), unpack(first.right.obs).reshape(pairs.obs.shape[2], -1))
    assert pairs.y[0].item() == label_value(logged.choices[answered[0]])
    # a tail the pool padded (its final step repeated) is not counted as real steps
    o, a = np.arange(12, dtype=np.float32).reshape(6, 2), np.arange(6, dtype=np.float32).reshape(6, 1)
    o[4:], a[4:] = o[3], a[3]
    assert offline._real_steps(o, a).tolist() == [True] * 4 + [False] * 2


def test_reward_env_with_a_preference_algo_is_refused_before_the_log_is_read(tmp_path, capsys):
    missing = str(tmp_path / "no-such-log.mcap")
    for algo in ("cpl", "ipl"):
        with pytest.raises(SystemExit) as exc:
            offline.main([missing, "--algo", algo, "--reward", "env"])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert f"--reward env does not apply to --algo {algo}: it learns from the log's labels directly" in err, err
    with pytest.raises(offline.ConfigError, match="takes no reward model"):
        offline.train(missing, OfflinePolicyConfig(algo="cpl"), reward_model=object())


def _controller(obs: np.ndarray) -> np.ndarray:
    """A Pendulum-v1 swing-up: pump energy E = ω²/2 + 15 cos θ towards the upright's 15 at full
    torque, then hold the top with PD (returns about -140 over 200 steps; random about -1270)."""
    c, s, w = obs
    if c > 0.9 and abs(w) < 4:
        u = -(10 * math.atan2(s, c) + 2 * w)
    else:
        u = 2.0 * np.sign(w * (15 - (0.5 * w * w + 15 * c))) if abs(w) > 1e-3 else 2.0
    return np.clip([u], -2, 2).astype(np.float32)


@pytest.fixture(scope="module")
def mixed_data_set(tmp_path_factory) -> Path:
    """A small offline PbRL data set as a user brings one: a Minari data set of 20 Pendulum-v1
    episodes of the controller with its actions replaced by random ones at rates 0.25 to 1
    (returns about -220 to -1270), imported, and 300 pairs of 50-step segments labeled by the
    oracle teacher (`pbrl offline label`)."""
    import os
    import warnings

    import gymnasium as gym
    minari = pytest.importorskip("minari")
    from minari.data_collector import EpisodeBuffer

    from labeler.config import LabelerConfig
    from offline.label import label_log
    from offline.import_minari import import_minari

    rng = np.random.default_rng(0)
    env = gym.make("Pendulum-v1")
    buffers = []
    for i, noise in enumerate(np.repeat([0.25, 0.5, 0.75, 1.0], 5)):
        o, _ = env.reset(seed=100 + i)
        obs, act, rew = [o], [], []
        for _ in range(200):
            a = _controller(o) if rng.random() >= noise else rng.uniform(-2, 2, 1).astype(np.float32)
            o, r, _, _, _ = env.step(a)
            obs.append(o), act.append(a), rew.append(r)
        buffers.append(EpisodeBuffer(id=i, seed=100 + i, observations=np.array(obs), actions=np.array(act),
                                     rewards=np.array(rew), terminations=np.zeros(200, bool),
                                     truncations=np.arange(200) == 199))
    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = minari.create_dataset_from_buffers(
                "pendulum/mixed-v0", buffers, env="Pendulum-v1", algorithm_name="noisy swing-up",
                author="pbrl", author_email="pbrl@example.org", code_permalink="https://example.org",
                description="test")
    finally:
        os.environ.pop("MINARI_DATASETS_PATH") if old is None else os.environ.update(MINARI_DATASETS_PATH=old)
    log = tmp_path_factory.mktemp("mixed") / "log.mcap"
    import_minari(Path(ds.storage.data_path).parent, log)
    label_log(str(log), LabelerConfig(teacher="oracle"), pairs=300, segment=50)
    return log


# Measured on this data set (2,000 updates, hidden [128, 128]; eval return against random's):
#   IPL -508 vs -1067 (seed 0), -205 vs -1220 (seed 1); held-out accuracy 0.95, 0.95
#   CPL (its CPL-BC defaults, 32 pairs a batch) -545 vs -1067, -339 vs -1220; accuracy 0.75, 0.65
#   (96 pairs a batch, the authors': -420, -445; 2.5 times the time)
#   CPL with the authors' λ 0.5 and no BC after the BC phase: -1209 vs -1067 (seed 0)
#   at 1,000 updates with hidden [64, 64] neither beat random (seed 1)
@pytest.mark.timeout(400)
@pytest.mark.parametrize("algo", ["ipl", "cpl"])
def test_ipl_and_cpl_beat_a_random_policy_on_a_labeled_offline_data_set(mixed_data_set, algo):
    torch.set_num_threads(1)
    result = offline.train(str(mixed_data_set), OfflinePolicyConfig(algo=algo, updates=2000, hidden=[128, 128],
                                                                     cpl_pairs=32, device="cpu"))
    assert result["labels"] + result["heldout"] == 300 and result["heldout"] > 0
    assert result["eval_return"] > result["random_return"] + 300, result
    assert result["heldout_accuracy"] >= 0.6, result
