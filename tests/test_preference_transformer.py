"""The Preference Transformer reward model (pbrl.nets.preference_transformer): a non-Markovian preference
it learns and the MLP ensemble cannot, snapshots, relabeling by episode windows, the config key,
and the offline refit from a run's log."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from conftest import REPO
from learner.rewards import add_episode_keys, label_with
from learner.transitions import chunk_to_transitions
from pbrl.config import ConfigError
from pbrl.log.reader import LogReader
from pbrl.nets.preference_transformer import SPEC_KIND, PreferenceTransformerEnsemble, episode_windows
from pbrl.nets.reward import RewardEnsemble
from pbrl.nets.reward_models import build_reward_model, model_from_snapshot
from pbrl.bus.schema import RewardModelSnapshot, decode, encode, unpack
from reward_service.config import RewardServiceConfig
from reward_service.service import check_online
from reward_service.training import PairData, fit

torch.set_num_threads(1)   # small nets: threads only contend on a small CI machine

HORIZON = 10
OBS_DIM, ACT_DIM = 3, 1


def later_peak_pairs(n: int, rng: np.random.Generator) -> PairData:
    """n pairs of HORIZON-step segments, each with one bump in obs[:, 0] at a random step τ (a
    circular shift of one fixed bump, so every segment holds the same multiset of bump values), the
    other inputs noise; the segment whose bump comes later is preferred. The obs carry no time
    index, so Σ_t r̂(s_t, a_t) is the same for both segments of a pair up to the noise: no per-step
    (Markovian) reward orders them."""
    bump = np.exp(-0.5 * ((np.arange(HORIZON) - HORIZON // 2) / 1.0) ** 2)

    def segments(peaks: np.ndarray) -> np.ndarray:
        x = rng.normal(0.0, 1.0, (len(peaks), HORIZON, OBS_DIM + ACT_DIM)).astype(np.float32)
        x[:, :, 0] = np.stack([np.roll(bump, p - HORIZON // 2) for p in peaks]) + rng.normal(0, 0.05, (len(peaks), HORIZON))
        return x

    left_peak = rng.integers(0, HORIZON, n)
    right_peak = (left_peak + rng.integers(1, HORIZON, n)) % HORIZON    # never the same step
    heldout = np.zeros(n, bool)
    heldout[rng.choice(n, n // 4, replace=False)] = True
    return PairData(segments(left_peak), segments(right_peak), (left_peak > right_peak).astype(np.float32), heldout)


def test_the_transformer_learns_a_preference_for_later_peaks_that_the_mlp_cannot():
    data = later_peak_pairs(400, np.random.default_rng(0))
    accuracy = {}
    for model in ("mlp", "transformer"):
        cfg = RewardServiceConfig(model=model, device="cpu", epochs=25, minibatch_size=32, lr=1e-3, seed=0)
        template = build_reward_model(cfg, OBS_DIM, ACT_DIM, HORIZON, torch.Generator().manual_seed(0))
        result = fit(template, data, cfg, np.random.default_rng(0))
        accuracy[model] = result.heldout_accuracy
    print(f"held-out accuracy on later-peak preferences: {accuracy}")
    # measured (100 held-out pairs): transformer 0.96, mlp 0.46 (chance: it cannot order them); with
    # data and fit seeds 1-3, 0.96-0.97 against 0.42-0.48. Stated bars, with room: 0.85 and a 0.3 lead
    assert accuracy["transformer"] >= 0.85, accuracy
    assert accuracy["transformer"] >= accuracy["mlp"] + 0.3, accuracy


def small_transformer(seed: int = 0, max_length: int = 4) -> PreferenceTransformerEnsemble:
    model = PreferenceTransformerEnsemble(OBS_DIM, ACT_DIM, members=2, embed_dim=8, layers=1, heads=2,
                                          max_length=max_length, generator=torch.Generator().manual_seed(seed))
    model.set_input_normaliser(torch.randn(50, OBS_DIM + ACT_DIM) * 2 + 1)
    model.norm_mean, model.norm_std, model.version, model.num_labels = 0.3, 1.7, 4, 12
    return model


def test_a_snapshot_round_trip_rebuilds_the_same_transformer():
    model = small_transformer()
    msg = decode(encode(model.to_snapshot()), RewardModelSnapshot)
    assert f'"kind": "{SPEC_KIND}"' in msg.spec_json
    back = model_from_snapshot(msg)
    assert isinstance(back, PreferenceTransformerEnsemble)
    assert (back.spec(), back.version, back.norm_mean, back.norm_std, back.num_labels) == \
           (model.spec(), 4, 0.3, 1.7, 12)
    x = torch.randn(5, 4, OBS_DIM + ACT_DIM)
    with torch.no_grad():
        assert torch.equal(back.segment_returns(x), model.segment_returns(x))
        assert torch.equal(back.step_rewards(x), model.step_rewards(x))
    # the dispatcher still reads the MLP ensemble's snapshots, and neither class reads the other's
    mlp = RewardEnsemble(OBS_DIM, ACT_DIM, 2, [8])
    assert isinstance(model_from_snapshot(mlp.to_snapshot()), RewardEnsemble)
    with pytest.raises(ValueError, match="preference_transformer_ensemble"):
        RewardEnsemble.from_snapshot(msg)


def test_relabeling_rewards_each_step_on_its_episode_window():
    """Transitions of two episodes in shuffled order, one with a missing step: each step's reward
    is r̂ at the last position of the window of up to max_length steps of its episode ending at it,
    the window stopping at the episode's start and at the gap."""
    rng = np.random.default_rng(1)
    model = small_transformer(max_length=4)
    episodes = [(7, s) for s in range(6)] + [(-3, s) for s in (0, 1, 2, 4, 5, 6)]   # -3 lacks step 3
    order = rng.permutation(len(episodes))
    episode = np.array([episodes[i][0] for i in order], np.int64)
    step = np.array([episodes[i][1] for i in order], np.int64)
    n = len(order)
    td = TensorDict({
        "observation": torch.randn(n, OBS_DIM), "action": torch.randn(n, ACT_DIM),
        "episode": torch.from_numpy(episode), "episode_step": torch.from_numpy(step),
        "reward_std": torch.zeros(n), "next": TensorDict({"reward": torch.zeros(n, 1)}, batch_size=[n]),
    }, batch_size=[n])
    expected_mean, expected_std = [], []
    for i in range(n):
        window = [i]
        while len(window) < 4:
            before = np.flatnonzero((episode == episode[i]) & (step == step[window[0]] - 1))
            if not len(before):
                break
            window.insert(0, int(before[0]))
        x = torch.cat([td["observation"][window], td["action"][window]], -1)[None]
        with torch.no_grad():
            members = (model.step_rewards(x)[:, 0, -1] - 0.3) / 1.7
        expected_mean.append(members.mean())
        expected_std.append(members.std(unbiased=False))
    label_with(model, td)
    assert torch.allclose(td["next", "reward"][:, 0], torch.stack(expected_mean), atol=1e-5)
    assert torch.allclose(td["reward_std"], torch.stack(expected_std), atol=1e-5)
    # without the episode keys the transformer refuses rather than guess the order
    with pytest.raises(ValueError, match="episode"):
        label_with(model, td.exclude("episode", "episode_step"))


def test_the_model_key_names_its_choices_and_the_online_service_refuses_the_transformer():
    with pytest.raises(ConfigError, match="mlp, transformer"):
        RewardServiceConfig(model="bogus")
    with pytest.raises(ConfigError, match="transformer_heads"):
        RewardServiceConfig(model="transformer", transformer_embed_dim=30, transformer_heads=4)
    with pytest.raises(ConfigError, match="offline-only.*pbrl offline reward"):
        check_online(RewardServiceConfig(model="transformer"))
    check_online(RewardServiceConfig())


def test_offline_reward_refits_a_transformer_from_the_log(tiny_run):
    done = subprocess.run([sys.executable, "-m", "pbrl.cli", "offline", "reward", str(tiny_run / "log.mcap"),
                           "--device", "cpu", "--set", "model=transformer", "--set", "epochs=8"],
                          cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    print(done.stdout)
    assert "refit model: Preference Transformer ensemble (3 members" in done.stdout, done.stdout
    held = re.search(r"held-out preference accuracy \(on the logged answers\): refit ([\d.]+)", done.stdout)
    judged = re.search(r"judged by the env reward: refit ([\d.]+)", done.stdout)
    assert held and judged, done.stdout
    # measured 0.91 on the env-judged test pairs after these 8 epochs (the MLP refit: 0.95 after 30);
    # stated bar, with room: 0.75
    assert float(judged[1]) >= 0.75, done.stdout


def test_episode_keys_follow_each_logged_episode_across_its_chunks(tiny_run):
    with LogReader(tiny_run / "log.mcap") as log:
        chunks = [m.msg for m in log.messages(["traj/*"])]
    td = torch.cat([add_episode_keys(chunk_to_transitions(c), c) for c in chunks])
    names = [(c.header.source_id, c.header.incarnation, c.env_index, int(e))
             for c in chunks for e in unpack(c.episode_id, "episode_id")]
    keys = td["episode"].tolist()
    assert len(set(zip(names, keys))) == len(set(names)) == len(set(keys))   # one key per episode
    assert td["episode_step"].tolist() == [int(s) for c in chunks for s in unpack(c.episode_step, "episode_step")]
    # every window holds consecutive steps of its own episode, ending at its step
    windows = episode_windows(td["episode"].numpy(), td["episode_step"].numpy(), 50)
    step, episode = td["episode_step"].numpy(), td["episode"].numpy()
    for row in np.random.default_rng(0).choice(len(td), 300, replace=False):
        w = windows[row][windows[row] >= 0]
        assert w[-1] == row and (episode[w] == episode[row]).all()
        assert (step[w] == np.arange(step[row] - len(w) + 1, step[row] + 1)).all()
        assert len(w) == min(50, step[row] + 1)   # the run logged every step of its episodes
