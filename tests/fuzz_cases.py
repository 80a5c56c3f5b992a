"""Bad input for every topic and queryable of a run: random bytes, empty and truncated payloads,
and well-formed messages that must still be refused (mismatched shapes, NaN, absurd sizes, bad
specs, out-of-range enums and steps, negative stamps, 12 MiB payloads).

``topic_cases(rng)`` -> {relative key: [payload, ...]} to put; ``query_cases(rng)`` ->
[(relative key, parameters, payload or None)] to ask. Every case is built here from the wire
format up, independently of the checks in pbrl/bus/validate.py.
"""

from __future__ import annotations

import json

import numpy as np

from pbrl.bus import schema as S
from pbrl.bus.loadgen import make_chunk

BIG = 12 << 20
U64_MAX = (1 << 64) - 1


def encoded(msg, seq: int = 0, stamp_ns: int | None = None, source: str = "stranger") -> bytes:
    S.stamp(msg.header, "ignored", source, seq, incarnation=424242)
    if stamp_ns is not None:
        msg.header.stamp_ns = stamp_ns
    msg.header.run_id = ""
    return S.encode(msg)


def _array(dtype: str, shape: list[int], data: bytes) -> S.Array:
    return S.Array(dtype=dtype, shape=shape, data=data)


def pendulum_chunk(rng: np.random.Generator, steps: int = 64) -> S.TrajectoryChunk:
    """A chunk that fits Pendulum-v1 (obs 3, action 1): the base the bad chunks are made from."""
    chunk = make_chunk(steps, rng, obs_dim=3, act_dim=1, nq=0, nv=0)
    chunk.env_id = "Pendulum-v1"
    return chunk


def _generic(rng: np.random.Generator, valid: bytes) -> list[bytes]:
    """What any topic gets: garbage, empty, truncated, the end marker alone, a huge blob."""
    return [
        b"",
        rng.bytes(1),
        rng.bytes(257),
        valid[: len(valid) // 2],
        valid[:-1],
        valid[3:],
        S._END_BYTES,                            # the end marker with nothing before it
        rng.bytes(BIG),
        valid[:-6] + rng.bytes(6),
    ]


def bad_chunks(rng: np.random.Generator) -> list[S.TrajectoryChunk]:
    out = []

    def variant(edit):
        c = pendulum_chunk(rng)
        edit(c)
        out.append(c)

    variant(lambda c: S.pack(np.zeros((10, 1), np.float32), c.action))          # 10 actions, 64 obs
    variant(lambda c: S.pack(np.zeros((64, 5), np.float32), c.obs))             # another env's obs
    variant(lambda c: S.pack(np.zeros((64, 7), np.float32), c.action))          # another env's actions
    variant(lambda c: S.pack(np.full((64, 3), np.nan, np.float32), c.obs))      # NaN observations
    variant(lambda c: S.pack(np.full((64, 1), np.inf, np.float32), c.action))   # inf actions
    variant(lambda c: S.pack(np.full(64, np.nan, np.float32), c.env_reward))
    variant(lambda c: c.obs.CopyFrom(_array("<f4", [U64_MAX, 3], b"")))          # shape 2^64-1
    variant(lambda c: c.obs.CopyFrom(_array("<f4", [1 << 40, 1 << 30], b"")))
    variant(lambda c: c.obs.CopyFrom(_array("<f4", [64, 3], b"\0" * 7)))         # bytes != shape
    variant(lambda c: c.obs.CopyFrom(_array("object", [64, 3], b"")))            # no such dtype
    variant(lambda c: c.obs.CopyFrom(_array(">f8", [64, 3], b"\0" * 64 * 24)))   # big-endian
    variant(lambda c: S.pack(np.array([999], np.int64), c.next_obs_step))       # index outside
    variant(lambda c: S.pack(np.array([-1, 63], np.int64), c.next_obs_step))
    variant(lambda c: S.pack(np.zeros((0,), np.int64), c.next_obs_step))         # no next obs
    variant(lambda c: S.pack(np.zeros((2, 3), np.float32), c.next_obs))          # next_obs count
    variant(lambda c: S.pack(np.zeros(3, bool), c.terminated))
    variant(lambda c: S.pack(np.zeros((64, 9)), c.qpos))                          # Pendulum has no qpos
    variant(lambda c: S.pack(np.zeros((5, 2)), c.qvel))                           # qvel of 5 steps
    variant(lambda c: S.pack(np.zeros(64, np.float32), c.episode_id))            # floats as ids
    variant(lambda c: c.ClearField("obs"))
    variant(lambda c: c.ClearField("action"))
    variant(lambda c: setattr(c, "env_id", "os:system"))
    variant(lambda c: setattr(c, "env_id", "HalfCheetah-v5"))
    long_chunk = pendulum_chunk(rng, steps=20_000)                               # over the step cap
    out.append(long_chunk)
    return out


def _policy(spec: dict, tensors: dict[str, np.ndarray], algo: str = "sac", version: int = 1) -> S.PolicyWeights:
    msg = S.PolicyWeights(version=version, algo=algo, spec_json=json.dumps(spec))
    S.pack_named(tensors, msg.tensors)
    return msg


def bad_weights(rng: np.random.Generator) -> list[S.PolicyWeights]:
    good = {"algo": "sac", "obs_dim": 3, "act_dim": 1, "discrete": False, "hidden": [8, 8],
            "action_low": [-2.0], "action_high": [2.0]}
    tiny = {"module.0.module.0.0.weight": np.zeros((8, 3), np.float32)}
    out = [
        S.PolicyWeights(version=U64_MAX, algo="sac", spec_json="{not json"),
        S.PolicyWeights(version=U64_MAX, algo="sac", spec_json="[]"),
        S.PolicyWeights(version=U64_MAX, algo="sac", spec_json='{"a":' * 5000 + "1" + "}" * 5000),
        _policy({**good, "hidden": [1 << 40]}, {}),                     # a net of 2^40 units
        _policy({**good, "hidden": [-3]}, {}),
        _policy({**good, "obs_dim": 17}, tiny),                         # another env's sizes
        _policy({**good, "act_dim": 6, "action_low": [-1.0] * 6, "action_high": [1.0] * 6}, tiny),
        _policy({**good, "discrete": True}, tiny),
        _policy({**good, "algo": "dqn"}, tiny, algo="dqn"),
        _policy({**good, "extra": 1}, tiny),
        _policy({**good, "action_low": [float("nan")]}, tiny),
        _policy(good, tiny, version=U64_MAX),                           # right spec, wrong tensors
        _policy(good, {"x": np.zeros((U64_MAX % 1000, 3), np.float32)}),
        _policy(good, {"module.0.module.0.0.weight": np.full((8, 3), np.nan, np.float32)}),
    ]
    return out


def _snapshot(spec: dict | str, version: int = U64_MAX, norm_std: float = 1.0, tensors=None) -> S.RewardModelSnapshot:
    msg = S.RewardModelSnapshot(version=version, spec_json=spec if isinstance(spec, str) else json.dumps(spec),
                                norm_mean=0.0, norm_std=norm_std, num_labels=1)
    S.pack_named(tensors or {}, msg.tensors)
    return msg


def bad_models(rng: np.random.Generator) -> list[S.RewardModelSnapshot]:
    good = {"kind": "mlp_ensemble", "members": 3, "obs_dim": 3, "act_dim": 1, "hidden": [8, 8],
            "state_only": False, "activation": "leaky_relu"}
    return [
        _snapshot("{oops"),
        _snapshot({**good, "kind": "transformer"}),
        _snapshot({**good, "members": 10 ** 9}),
        _snapshot({**good, "obs_dim": "3"}),
        _snapshot({k: v for k, v in good.items() if k != "hidden"}),
        _snapshot({**good, "hidden": [1 << 30, 1 << 30]}),
        _snapshot({**good, "obs_dim": 17, "act_dim": 6}),             # another env's sizes
        _snapshot({**good, "state_only": "yes"}),
        _snapshot(good, norm_std=0.0),
        _snapshot(good, norm_std=float("nan")),
        _snapshot(good, tensors={"weights.0": np.zeros((3, 4, 8), np.float32)}),   # wrong tensors
        _snapshot(good, tensors={"weights.0": np.full((3, 4, 8), np.inf, np.float32)}),
    ]


def bad_credits() -> list[S.FlowControl]:
    out = [S.FlowControl(window_chunks=U64_MAX), S.FlowControl(window_chunks=1 << 40)]
    msg = S.FlowControl(window_chunks=8)
    for actor in ("actor-0", "actor-1"):
        msg.credits.add(source_id=actor, incarnation=0, granted_seq=U64_MAX, received_seq=0)
    out.append(msg)
    return out


def bad_labels(rng: np.random.Generator) -> list[S.Label]:
    return [
        S.Label(query_id="q0000000", labeler_id="stranger", choice=99),
        S.Label(query_id="q0000000", labeler_id="stranger", choice=S.Choice.LEFT, response_time_s=float("nan")),
        S.Label(query_id="q" * (1 << 20), labeler_id="stranger", choice=S.Choice.LEFT),
        S.Label(query_id="q0000000", labeler_id="x" * 5000, choice=S.Choice.LEFT),
        S.Label(query_id="never-issued", labeler_id="stranger", choice=S.Choice.LEFT),
        S.Label(query_id="q0000000", labeler_id="labeler-oracle", choice=S.Choice.LEFT),  # not its topic
    ]


def bad_metrics() -> list[S.Metrics]:
    out = [S.Metrics(role="learner", step=1 << 63), S.Metrics(role="learner", step=U64_MAX),
           S.Metrics(role="x" * 10_000, step=1)]
    many = S.Metrics(role="learner", step=5)
    many.values.update({f"v{i}": float(i) for i in range(10_000)})
    out.append(many)
    nan = S.Metrics(role="learner", step=5)
    nan.values.update({"eval_return": float("nan"), "updates": float("inf")})
    out.append(nan)
    return out


def bad_statuses() -> list[S.ProcessStatus]:
    return [S.ProcessStatus(role="learner", state=77), S.ProcessStatus(role="r" * 10_000, state=2)]


def bad_queries(rng: np.random.Generator) -> list[S.PreferenceQuery]:
    q = S.PreferenceQuery(query_id="q9999999", env_id="not.a.module:Env")
    return [q, S.PreferenceQuery(query_id="q" * 100_000, env_id="Pendulum-v1")]


def topic_cases(rng: np.random.Generator) -> dict[str, list[bytes]]:
    """relative key -> payloads. Well-formed cases also go out with a negative header stamp."""
    chunks = bad_chunks(rng)
    valid = {
        "traj/stranger": encoded(pendulum_chunk(rng)),
        "policy/weights": encoded(bad_weights(rng)[-1]),
        "flow/credits": encoded(S.FlowControl(window_chunks=8)),
        "reward/model": encoded(bad_models(rng)[0]),
        "queries/issued": encoded(bad_queries(rng)[0]),
        "labels/stranger": encoded(bad_labels(rng)[0]),
        "acks/labeler-oracle": encoded(S.LabelAck(query_id="q0000000", labeler_id="labeler-oracle")),
        "metrics/stranger": encoded(bad_metrics()[0]),
        "status/learner/learner": encoded(bad_statuses()[0]),
    }
    formed = {
        "traj/stranger": chunks,
        "traj/actor-0": chunks[:3],                       # under a real actor's name
        "policy/weights": bad_weights(rng),
        "flow/credits": bad_credits(),
        "reward/model": bad_models(rng),
        "queries/issued": bad_queries(rng),
        "labels/stranger": bad_labels(rng),
        # the last is well formed, but from the stranger's process: refused (refused/labels/source)
        "labels/labeler-oracle": [*bad_labels(rng)[:2],
                                  S.Label(query_id="q0000001", labeler_id="labeler-oracle", teacher="oracle",
                                          choice=S.Choice.LEFT)],
        "acks/labeler-oracle": [S.LabelAck(query_id="q" * 100_000, labeler_id="labeler-oracle", accepted=True)],
        "metrics/stranger": bad_metrics(),
        "status/learner/learner": bad_statuses(),
    }
    cases: dict[str, list[bytes]] = {}
    for key, payload in valid.items():
        cases[key] = _generic(rng, payload)
    for key, msgs in formed.items():
        out = cases.setdefault(key, [])
        for i, msg in enumerate(msgs):
            out.append(encoded(msg, seq=i))
        out.append(encoded(msgs[0], seq=len(msgs), stamp_ns=-(1 << 62)))   # a negative stamp
    return cases


def query_cases(rng: np.random.Generator) -> list[tuple[str, str, bytes | None]]:
    """(relative queryable key, parameters, payload) to ask."""
    over_cap = S.RewardPredictRequest()
    S.pack(np.zeros((200_000, 3), np.float32), over_cap.obs)
    S.pack(np.zeros((200_000, 1), np.float32), over_cap.action)
    huge_shape = S.RewardPredictRequest(obs=_array("<f4", [10 ** 8, 3], b""))
    nan = S.RewardPredictRequest()
    S.pack(np.full((4, 3), np.nan, np.float32), nan.obs)
    S.pack(np.zeros((4, 1), np.float32), nan.action)
    wrong = S.RewardPredictRequest()
    S.pack(np.zeros((4, 17), np.float32), wrong.obs)
    out: list[tuple[str, str, bytes | None]] = []
    for payload in (b"", rng.bytes(100), encoded(over_cap), encoded(huge_shape), encoded(nan),
                    encoded(wrong), encoded(wrong)[:-2], encoded(S.Label(query_id="x"))):
        out.append(("reward/predict", "", payload))
    # the labeler id is the key's last chunk. A pull that is granted holds a query from the run's
    # labeler for its lease (a finite lease_s over max_lease_s: for max_lease_s), so the granted
    # ones here ask for a second at most. (A key must fit one zenoh batch: zenoh 1.10 panics on a
    # get of a 100,000-character key instead of refusing it, so the long id is 5000 characters.)
    for labeler, params in (("stranger", "labeler="), ("stranger", "labeler=a&lease_s=5"),
                            ("stranger", "lease_s=nan"), ("stranger", "lease_s=inf"),
                            ("stranger", "lease_s=-1"), ("stranger", "lease_s=1e309"), ("stranger", "lease_s=0"),
                            ("stranger", "lease_s=x"), ("a" * 5000, "lease_s=1"), ("*", "lease_s=1"),
                            ("labeler-oracle", "labeler=stranger&lease_s=1"),
                            ("stranger", "&&&==;;&lease_s=0.5")):
        out.append((f"queries/next/{labeler}", params, None))
    out.append(("queries/**", "lease_s=1", None))
    for key in ("policy/latest", "reward/latest"):
        out.append((key, "x=1", rng.bytes(64)))
    return out
