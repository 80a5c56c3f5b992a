"""The shared reward ensemble: snapshot round trip, normalised outputs, clear input errors; the
registry of reward model kinds and its one snapshot reader."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO
from pbrl.bus import schema as S
from pbrl.nets.preference_transformer import PreferenceTransformerEnsemble
from pbrl.nets.reward import RewardEnsemble
from pbrl.nets import REWARD_MODELS
from pbrl.nets.reward_models import build_reward_model, model_from_snapshot, register, registered
from reward_service.config import RewardServiceConfig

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


def test_the_registry_reads_each_kinds_snapshots_and_refuses_unknown_kinds():
    transformer = PreferenceTransformerEnsemble(3, 1, members=2, embed_dim=8, heads=2, max_length=4)
    mlp = RewardEnsemble(obs_dim=3, act_dim=1, members=2, hidden=[4])
    assert set(registered()) == set(REWARD_MODELS) == {"mlp", "transformer"}   # the light table's names are the registry's
    for model, name, kind in ((mlp, "mlp", "mlp_ensemble"), (transformer, "transformer", "preference_transformer_ensemble")):
        assert (type(model).name, type(model).kind, model.spec()["kind"]) == (name, kind, kind)
        back = model_from_snapshot(S.decode(S.encode(model.to_snapshot()), S.RewardModelSnapshot))
        assert type(back) is type(model) and back.spec() == model.spec()
        assert type(model.fresh()) is type(model) and model.fresh().spec() == model.spec()
        cfg = RewardServiceConfig(model=name, ensemble_size=2, hidden_sizes=[4], transformer_embed_dim=8,
                                  transformer_heads=2)
        assert type(build_reward_model(cfg, 3, 1, 4)) is type(model)
    msg = mlp.to_snapshot()
    msg.spec_json = msg.spec_json.replace("mlp_ensemble", "reed_encoder")
    with pytest.raises(ValueError, match="kind 'reed_encoder', this pbrl reads 'mlp_ensemble' or "
                                         "'preference_transformer_ensemble'"):
        model_from_snapshot(msg)
    with pytest.raises(ValueError, match="clashes with pbrl.nets.reward.RewardEnsemble"):
        register("mlp", "another_kind")(type("Other", (RewardEnsemble,), {}))
    assert registered()["mlp"] is RewardEnsemble


def test_the_registry_imports_no_kind_so_that_no_import_circle_is_possible():
    code = ("import sys, pbrl.nets.reward_models; "
            "print(sorted(m for m in sys.modules if m.startswith('pbrl.nets.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "['pbrl.nets.reward_models']"
    # the first read of the registry imports every kind pbrl.nets.REWARD_MODELS names, no caller need
    code = "import pbrl.nets.reward_models as R; print(sorted(R.registered()))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "['mlp', 'transformer']"
