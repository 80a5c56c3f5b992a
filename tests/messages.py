"""One fully populated example of every message type, for round-trip and transport tests."""

from __future__ import annotations

import numpy as np

from pbrl.bus import schema as S
from pbrl.bus.loadgen import make_chunk


def segment(rng: np.random.Generator, h: int = 50) -> S.Segment:
    seg = S.Segment(source_id="actor-1", env_index=2, episode_id=7, start_step=100)
    S.pack(rng.standard_normal((h, 17), dtype=np.float32), seg.obs)
    S.pack(rng.standard_normal((h, 6), dtype=np.float32), seg.action)
    S.pack(rng.standard_normal(h, dtype=np.float32), seg.env_reward)
    S.pack(rng.standard_normal((h, 9)), seg.qpos)
    S.pack(rng.standard_normal((h, 9)), seg.qvel)
    S.pack(np.arange(h) * 0.05, seg.sim_time)
    return seg


def examples(seed: int = 0) -> dict[str, S.Message]:
    """relative topic -> message (the topic each is published on)."""
    rng = np.random.default_rng(seed)
    chunk = make_chunk(64, rng)
    S.pack(rng.standard_normal(64, dtype=np.float32), chunk.log_prob)

    weights = S.PolicyWeights(version=12, algo="sac", spec_json='{"hidden": [256, 256]}',
                              learner_step=5000, env_steps=20000)
    S.pack_named({"actor.0.weight": rng.standard_normal((256, 17), dtype=np.float32),
                  "actor.0.bias": np.zeros(256, np.float32)}, weights.tensors)

    credits = S.FlowControl(window_chunks=8)
    credits.credits.add(source_id="actor-0", incarnation=77, granted_seq=1280)
    credits.credits.add(source_id="actor-1", incarnation=78, granted_seq=640)

    model = S.RewardModelSnapshot(version=3, spec_json='{"members": 3}', norm_mean=0.25,
                                  norm_std=1.5, num_labels=200, heldout_accuracy=0.91)
    S.pack_named({f"member{i}.0.weight": rng.standard_normal((64, 23), dtype=np.float32)
                  for i in range(3)}, model.tensors)

    request = S.RewardPredictRequest()
    S.pack(rng.standard_normal((32, 17), dtype=np.float32), request.obs)
    S.pack(rng.standard_normal((32, 6), dtype=np.float32), request.action)

    reply = S.RewardPredictReply(model_version=3)
    S.pack(rng.standard_normal((3, 32), dtype=np.float32), reply.member_reward)
    S.pack(rng.standard_normal(32, dtype=np.float32), reply.mean)
    S.pack(rng.random(32, dtype=np.float32), reply.std)

    query = S.PreferenceQuery(query_id="q-000042", model_version=3, acquisition="bald",
                              score=0.37, env_id="HalfCheetah-v5",
                              lease_expires_ns=1_800_000_000_000_000_000)
    query.left.CopyFrom(segment(rng))
    query.right.CopyFrom(segment(rng))

    label = S.Label(query_id="q-000042", labeler_id="oracle-0", teacher="oracle",
                    choice=S.Choice.RIGHT, model_version=3, response_time_s=0.012)

    ack = S.LabelAck(query_id="q-000042", labeler_id="oracle-0", accepted=False,
                     reason="query q-000042 was already answered", labels_total=17,
                     queue_length=3, budget_total=500)

    metrics = S.Metrics(role="learner", step=20000)
    metrics.values.update({"eval/return": -350.5, "loss/critic": 0.125, "updates_per_s": 101.0})

    status = S.ProcessStatus(role="actor", state=S.ProcessStatus.RUNNING, pid=1234,
                             hostname="host-a", detail="stepping")
    status.info.update({"env": "HalfCheetah-v5", "num_envs": "4"})

    return {
        "traj/actor-0": chunk,
        "policy/weights": weights,
        "flow/credits": credits,
        "reward/model": model,
        "reward/predict": request,   # the request travels as a query payload
        "reward/predict#reply": reply,
        "queries/next/oracle-0": query,
        "labels/oracle-0": label,
        "acks/oracle-0": ack,
        "metrics/learner": metrics,
        "status/actor/actor-0": status,
    }
