"""A stand-in for the reward service's side of the query protocol, for labeler tests.

Builds N preference queries from a real rollout of a MuJoCo env (random actions; qpos, qvel and
sim_time recorded from ``env.unwrapped.data``) and then, exactly as the reward service does:

- serves ``queries/next?labeler=ID&lease_s=S``: replies with one pending PreferenceQuery leased to
  ID until ``lease_expires_ns``, or with nothing when none is pending; a query is never leased to
  two labelers at once, and an unanswered lease expires back into the queue;
- with ``--wait-for-labelers N``, holds each labeler's pull (its latest, for up to HOLD_S) until
  N distinct labelers are pulling at once, then answers all of them together: a test's labelers
  each get a query from the first one, however far apart they started (a liveliness token is no
  proof that a labeler is pulling yet);
- answers every Label on ``labels/<id>`` with a LabelAck on ``acks/<id>``: accepted once per query
  id (SKIP is accepted as a decline: the query is dropped, not counted as a label), refused with
  the reason for an unknown, already answered, unleased or expired query.

With ``--claim-env-id ID`` (repeatable) the first queries claim these env ids, one each (what a
broken or hostile service might send). Prints ``ready`` once serving, one ``label ...`` line per Label and ``all answered`` when no
query is left.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from urllib.parse import parse_qsl

import numpy as np

from pbrl import schema as S
from pbrl.bus import Bus, BusClosed
from pbrl.config import add_bus_arguments, bus_config_from_args

HOLD_S = 2.0   # a held pull is let go (answered with nothing) well before the labeler gives up on it


def rollout(env_id: str, steps: int, seed: int) -> dict[str, np.ndarray]:
    """``steps`` random-action steps of one episode stream (reset on termination)."""
    import gymnasium as gym

    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    data = env.unwrapped.data
    out: dict[str, list] = {k: [] for k in ("obs", "action", "env_reward", "qpos", "qvel", "sim_time")}
    for _ in range(steps):
        out["obs"].append(np.asarray(obs, np.float32))
        out["qpos"].append(data.qpos.copy())
        out["qvel"].append(data.qvel.copy())
        out["sim_time"].append(float(data.time))
        action = env.action_space.sample()
        obs, reward, terminated, truncated, _ = env.step(action)
        out["action"].append(np.asarray(action, np.float32))
        out["env_reward"].append(np.float32(reward))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return {k: np.asarray(v, np.float64 if k in ("qpos", "qvel", "sim_time") else np.float32)
            for k, v in out.items()}


def make_queries(env_id: str, count: int, horizon: int, seed: int) -> list[S.PreferenceQuery]:
    roll = rollout(env_id, 2 * count * horizon, seed)
    queries = []
    for i in range(count):
        q = S.PreferenceQuery(query_id=f"q-{i:04d}", model_version=7, acquisition="uniform",
                              env_id=env_id)
        for side, part in ((q.left, 2 * i), (q.right, 2 * i + 1)):
            lo, hi = part * horizon, (part + 1) * horizon
            side.source_id, side.episode_id, side.start_step = "actor-0", 0, lo
            for name in ("obs", "action", "env_reward", "qpos", "qvel", "sim_time"):
                S.pack(roll[name][lo:hi], getattr(side, name))
        queries.append(q)
    return queries


@dataclass
class Lease:
    labeler: str
    expires_ns: int


def parse_parameters(text: str) -> dict[str, str]:
    """``labeler=ID&lease_s=S`` (zenoh's own separator ``;`` is accepted as well)."""
    return dict(parse_qsl(text.replace(";", "&")))


def main() -> int:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    parser.add_argument("--run", required=True)
    parser.add_argument("--id", default="reward-service")
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--queries", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=25, help="segment length H")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget", type=int, default=0, help="reported as budget_total")
    parser.add_argument("--max-lease", type=float, default=3600.0, help="cap on a lease, s")
    parser.add_argument("--wait-for-labelers", type=int, default=0,
                        help="serve no query until this many labelers are pulling at once")
    parser.add_argument("--claim-env-id", action="append", default=[],
                        help="the env id the next of the first queries claims, repeatable")
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    queries = {q.query_id: q for q in make_queries(args.env, args.queries, args.horizon, args.seed)}
    order = list(queries)
    for qid, env_id in zip(order, args.claim_env_id):
        queries[qid].env_id = env_id
    leases: dict[str, Lease] = {}
    answered: dict[str, S.Label] = {}
    stored = 0
    with Bus(bus_config_from_args(args), args.run, role="reward-service", process_id=args.id) as bus:
        server = bus.serve(bus.topics.queries_next)
        labels = bus.subscribe(bus.topics.labels_all, S.Label)
        acks: dict[str, object] = {}
        print("ready", flush=True)
        opened = args.wait_for_labelers == 0
        held: dict[str, tuple[object, float]] = {}   # labeler -> (its pull, when it came), until opened

        def pending() -> list[str]:
            now = time.time_ns()
            return [qid for qid in order if qid not in answered
                    and (qid not in leases or leases[qid].expires_ns <= now)]

        def lease_next(request) -> None:
            params = parse_parameters(str(request.parameters))
            labeler = params.get("labeler", "")
            lease_s = min(float(params.get("lease_s", 30)), args.max_lease)
            waiting = pending()
            if labeler and waiting:
                qid = waiting[0]
                leases[qid] = Lease(labeler, time.time_ns() + int(lease_s * 1e9))
                reply = S.PreferenceQuery()
                reply.CopyFrom(queries[qid])
                reply.lease_expires_ns = leases[qid].expires_ns
                bus.reply(request, reply)
            request.drop()

        def hold(request) -> None:
            labeler = parse_parameters(str(request.parameters)).get("labeler", "")
            if labeler in held:
                held.pop(labeler)[0].drop()
            held[labeler] = (request, time.monotonic())

        try:
            while not stop.is_set():
                idle = True
                for labeler, (request, since) in list(held.items()):
                    if time.monotonic() - since > HOLD_S:
                        del held[labeler]
                        request.drop()
                request = server.get(timeout=0)
                if request is not None:
                    idle = False
                    if opened:
                        lease_next(request)
                    else:
                        hold(request)
                        if len(held) >= args.wait_for_labelers:
                            opened = True
                            print(f"open: {', '.join(sorted(held))} pulling", flush=True)
                            for request, _ in held.values():
                                lease_next(request)
                            held.clear()
                got = labels.get(timeout=0)
                if got is not None:
                    idle = False
                    label = got.msg
                    lease = leases.get(label.query_id)
                    if label.query_id not in queries:
                        reason = "unknown query id"
                    elif label.query_id in answered:
                        reason = f"already answered by {answered[label.query_id].labeler_id}"
                    elif lease is None or lease.labeler != label.labeler_id:
                        reason = "not leased to this labeler"
                    elif lease.expires_ns <= time.time_ns():
                        reason = "lease expired"
                    else:
                        reason = ""
                        answered[label.query_id] = label
                        stored += label.choice != S.Choice.SKIP
                    ack = S.LabelAck(query_id=label.query_id, labeler_id=label.labeler_id,
                                     accepted=not reason, reason=reason, labels_total=stored,
                                     queue_length=len(pending()), budget_total=args.budget)
                    if label.labeler_id not in acks:
                        acks[label.labeler_id] = bus.publisher(bus.topics.acks(label.labeler_id))
                    acks[label.labeler_id].put(ack)
                    print(f"label {label.query_id} by {label.labeler_id} ({label.teacher}) "
                          f"{S.Choice.Name(label.choice)} model_version={label.model_version} "
                          f"{'accepted' if not reason else 'refused: ' + reason}", flush=True)
                    if len(answered) == len(queries):
                        print("all answered", flush=True)
                if idle:
                    time.sleep(0.002)
        except BusClosed:
            pass
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
