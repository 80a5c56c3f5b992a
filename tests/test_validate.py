"""The checks of pbrl/bus/validate.py refuse every bad case of tests/fuzz_cases.py and let good
messages through; a guarded handler counts what goes wrong and lets the caller go on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fuzz_cases as F
from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.nets.policy import build_policy, from_message, spec_for_env, to_message
from pbrl.nets.reward import RewardEnsemble

PENDULUM = V.EnvSpec("Pendulum-v1", (3,), (1,), False, 0, (-2.0,), (2.0,))


def roundtrip(msg):
    """The message as a receiver sees it: encoded and decoded again."""
    return S.decode(S.encode(msg), type(msg), "test")


def test_env_spec_of_a_registered_env_and_refusal_of_module_ids():
    assert V.EnvSpec.of("Pendulum-v1") == PENDULUM
    hopper = V.EnvSpec.of("Hopper-v5")
    assert (hopper.obs_shape, hopper.act_shape, hopper.nq, hopper.nv) == ((11,), (3,), 6, 6)
    for bad in ("os:system", "not.a.module:Env", "NoSuchEnv-v9", ""):
        with pytest.raises(V.Refused) as err:
            V.check_env_id(bad, "t")
        assert err.value.reason == "env"


def test_every_bad_chunk_is_refused_and_a_good_one_passes():
    rng = np.random.default_rng(0)
    V.check_chunk(roundtrip(F.pendulum_chunk(rng)), "traj/a", PENDULUM)
    reasons = set()
    for i, chunk in enumerate(F.bad_chunks(rng)):
        with pytest.raises(S.MessageError) as err:
            V.check_chunk(roundtrip(chunk), "traj/a", PENDULUM)
            raise AssertionError(f"bad chunk {i} passed")
        reasons.add(getattr(err.value, "reason", "undecodable"))
    assert {"shape", "nonfinite", "too_big", "env", "missing", "dtype"} <= reasons, reasons


def refused_or_unbuildable(messages, check, build) -> None:
    """Each message is refused by ``check``, or passes it and ``build`` raises ValueError."""
    for msg in messages:
        msg = roundtrip(msg)
        try:
            check(msg, "t", PENDULUM)
        except S.MessageError:
            continue
        with pytest.raises(ValueError):  # passes the spec check: the tensors do not fit
            build(msg)


def test_policy_weights_must_act_in_the_env_and_fit_the_network():
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    spec = spec_for_env(env, "sac", [8, 8])
    good = roundtrip(to_message(build_policy(spec), spec, 3))
    V.check_policy_spec(good, "policy/weights", PENDULUM)
    policy, _ = from_message(good)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    refused_or_unbuildable(F.bad_weights(np.random.default_rng(0)), V.check_policy_spec,
                           lambda msg: from_message(msg, policy))
    for name, value in policy.state_dict().items():  # a refused message changed nothing
        torch.testing.assert_close(value, before[name])


def test_policy_spec_obs_norm_must_be_a_bool_and_old_specs_without_it_pass():
    import json

    import gymnasium as gym

    spec = spec_for_env(gym.make("Pendulum-v1"), "ppo", [8, 8], obs_norm=True)
    good = roundtrip(to_message(build_policy(spec), spec, 1))
    assert V.check_policy_spec(good, "policy/weights", PENDULUM)["obs_norm"] is True
    assert from_message(good)[1].obs_norm
    old = spec_for_env(gym.make("Pendulum-v1"), "ppo", [8, 8])
    old_msg = roundtrip(to_message(build_policy(old), old, 1))
    assert "obs_norm" not in json.loads(old_msg.spec_json)  # as a spec read before the key existed
    V.check_policy_spec(old_msg, "policy/weights", PENDULUM)
    assert not from_message(old_msg)[1].obs_norm
    for bad in (1, "yes", None, [True]):
        msg = roundtrip(good)
        msg.spec_json = json.dumps({**json.loads(good.spec_json), "obs_norm": bad})
        with pytest.raises(V.Refused) as err:
            V.check_policy_spec(msg, "policy/weights", PENDULUM)
        assert err.value.reason == "spec"


def test_every_policy_learner_has_its_networks_and_a_spec_it_cannot_act_with_is_refused():
    import json

    from pbrl.algorithms import POLICY_LEARNERS
    from pbrl.nets.policy import NETWORKS, PolicySpec

    for name, learner in POLICY_LEARNERS.items():
        assert learner.network in NETWORKS, name
        assert not learner.discrete_actions or learner.discrete_network in NETWORKS, name
    # a spec naming a learner without a policy network for discrete actions (SAC)
    spec = PolicySpec("ppo", 4, 2, True, [8, 8])
    msg = roundtrip(to_message(build_policy(spec), spec, 1))
    V.check_policy_spec(msg, "policy/weights")
    msg.algo = "sac"
    msg.spec_json = json.dumps({**json.loads(msg.spec_json), "algo": "sac"})
    with pytest.raises(V.Refused, match="no policy network for discrete actions") as err:
        V.check_policy_spec(msg, "policy/weights")
    assert err.value.reason == "spec"
    with pytest.raises(ValueError, match="no policy network for discrete actions"):
        build_policy(PolicySpec("sac", 4, 2, True, [8, 8]))


def test_reward_snapshots_must_describe_an_ensemble_for_the_env():
    good = RewardEnsemble(3, 1, members=3, hidden=[8, 8]).to_snapshot()
    V.check_reward_spec(roundtrip(good), "reward/model", PENDULUM)
    refused_or_unbuildable(F.bad_models(np.random.default_rng(0)), V.check_reward_spec,
                           RewardEnsemble.from_snapshot)


@pytest.mark.parametrize("make, check", [
    (lambda: F.bad_labels(np.random.default_rng(0))[:4], V.check_label),
    (F.bad_metrics, V.check_metrics),
    (F.bad_statuses, V.check_status),
    (lambda: F.bad_queries(np.random.default_rng(0)), V.check_query),
    (lambda: F.bad_credits(), V.check_flow_control),
])
def test_small_messages_out_of_range_are_refused(make, check):
    for msg in make():
        if isinstance(msg, S.Metrics) and msg.role == "learner" and msg.step == 5 and len(msg.values) < 10:
            check(roundtrip(msg), "metrics/x")   # NaN and inf values are allowed metrics
            continue
        with pytest.raises(V.Refused):
            check(roundtrip(msg), "x")


def test_predict_requests_over_the_row_cap_are_refused_before_any_allocation():
    req = S.RewardPredictRequest(obs=S.Array(dtype="<f4", shape=[10 ** 12, 3], data=b""))
    with pytest.raises(V.Refused) as err:
        V.check_predict_request(roundtrip(req), "reward/predict", max_rows=1000)
    assert err.value.reason == "too_big" and "max_predict_rows" in str(err.value)
    ok = S.RewardPredictRequest()
    S.pack(np.zeros((10, 3), np.float32), ok.obs)
    obs, act = V.check_predict_request(roundtrip(ok), "reward/predict", max_rows=1000)
    assert obs.shape == (10, 3) and act is None


def test_guard_counts_refusals_and_errors_by_topic_and_reason_and_lets_the_caller_go_on():
    refusals = V.Refusals()
    for i in range(3):
        with refusals.guard("pbrl/run/traj/stranger-" + str(i)):
            raise V.Refused("pbrl/run/traj/x", "shape", "bad")
    with refusals.guard("pbrl/run/policy/weights"):
        raise IndexError("boom")
    with refusals.guard("pbrl/run/policy/weights"):
        pass
    assert refusals.counts == {"refused/traj/shape": 3, "refused/policy/weights/error_IndexError": 1}
    with pytest.raises(OSError):       # the role's own disk failing is not an input's fault
        with refusals.guard("pbrl/run/labels/a"):
            raise OSError(28, "No space left on device")


def test_fixed_horizon_variants_run_their_full_episode_and_pass_the_env_check():
    from pbrl import envs

    for fixed in envs.FIXED_HORIZON.values():
        assert V.check_env_id(fixed, "queries/next") == fixed
    env = envs.make("pbrl/Hopper-fixed-v5")
    env.reset(seed=0)
    env.action_space.seed(0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
    assert (steps, terminated, truncated) == (1000, False, True)  # Hopper-v5 falls within ~50 steps
    fixed, base = V.EnvSpec.of("pbrl/Hopper-fixed-v5"), V.EnvSpec.of("Hopper-v5")
    assert fixed.env_id == "pbrl/Hopper-fixed-v5" and (fixed.obs_shape, fixed.nq) == (base.obs_shape, base.nq)
