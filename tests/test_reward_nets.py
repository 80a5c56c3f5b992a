"""The shared reward ensemble: snapshot round trip, normalised outputs, clear input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pbrl.bus import schema as S
from pbrl.nets.reward import RewardEnsemble

torch.set_num_threads(1)


def test_snapshot_round_trip_predicts_the_same_normalised_rewards():
    gen = torch.Generator().manual_seed(3)
    model = RewardEnsemble(obs_dim=12, act_dim=2, members=4, hidden=[16, 8], generator=gen)
    model.set_input_normaliser(torch.randn(100, 14) * 3 + 1)
    model.version, model.norm_mean, model.norm_std, model.num_labels = 7, 0.25, 2.0, 40
    model.heldout_accuracy = 0.9
    obs = torch.randn(32, 3, 4)  # multi-dim observations are flattened per step
    act = torch.randn(32, 2)

    msg = S.decode(S.encode(model.to_snapshot()), S.RewardModelSnapshot)
    again = RewardEnsemble.from_snapshot(msg)
    assert (again.version, again.num_labels, again.heldout_accuracy) == (7, 40, 0.9)
    members, mean, std = again.predict(obs, act)
    assert members.shape == (4, 32) and mean.shape == (32,) and std.shape == (32,)
    ref = model.predict(obs, act)
    for a, b in zip((members, mean, std), ref):
        torch.testing.assert_close(a, b)
    raw = model.raw(model.inputs(obs, act))
    torch.testing.assert_close(members, (raw - 0.25) / 2.0)
    torch.testing.assert_close(std, members.std(0, unbiased=False))
    # members really are different nets
    assert (members[0] - members[1]).abs().max() > 1e-3


def test_state_only_model_ignores_actions_and_bad_sizes_are_named():
    model = RewardEnsemble(obs_dim=5, members=2, hidden=[8], state_only=True)
    _, mean, _ = model.predict(np.ones((3, 5), np.float32), None)
    assert mean.shape == (3,)
    with pytest.raises(ValueError, match="observation size 4 .* obs_dim 5"):
        model.predict(np.ones((3, 4), np.float32))
    sa = RewardEnsemble(obs_dim=5, act_dim=2, members=2, hidden=[8])
    with pytest.raises(ValueError, match="r̂\\(s,a\\): send actions"):
        sa.predict(np.ones((3, 5), np.float32), None)
    with pytest.raises(ValueError, match="action size 3 .* act_dim 2"):
        sa.predict(np.ones((3, 5), np.float32), np.ones((3, 3), np.float32))
    with pytest.raises(ValueError, match="one action per observation"):
        sa.predict(np.ones((3, 5), np.float32), np.ones((2, 2), np.float32))


def test_a_snapshot_that_does_not_match_its_spec_is_refused():
    msg = RewardEnsemble(obs_dim=3, act_dim=1, members=2, hidden=[4]).to_snapshot()
    del msg.tensors[0]
    with pytest.raises(ValueError, match="do not match the spec"):
        RewardEnsemble.from_snapshot(msg)
    msg = RewardEnsemble(obs_dim=3, act_dim=1, members=2, hidden=[4]).to_snapshot()
    msg.norm_std = 0.0
    with pytest.raises(ValueError, match="normaliser"):
        RewardEnsemble.from_snapshot(msg)
