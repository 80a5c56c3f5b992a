"""A stand-in for the reward service's side of the query protocol, for labeler tests.

Builds N preference queries from a real rollout of a MuJoCo env (random actions; qpos, qvel and
sim_time recorded from ``env.unwrapped.data``) and keeps them in the reward service's own
:class:`reward_service.queries.QueryBook` (journal in a temporary folder), so leases, answers,
refusals and the counts an ack reports are the service's, not a copy of them:

- serves ``queries/next/<ID>?lease_s=S`` as the service does: one pending PreferenceQuery
  leased to ID for S seconds, cut to --max-lease, until ``lease_expires_ns``, or nothing when none
  is free; an error reply for a bad labeler id, a ``labeler=`` parameter naming another one, or a
  lease_s that is not a number > 0; a query is never leased to two labelers at once, and an
  unanswered lease expires back into the queue;
- with ``--wait-for-labelers N``, holds each labeler's pull (its latest, for up to HOLD_S) until
  N distinct labelers are pulling at once, then answers all of them together: a test's labelers
  each get a query from the first one, however far apart they started (a liveliness token is no
  proof that a labeler is pulling yet). This alone is the stand-in's own;
- answers every Label on ``labels/<id>`` with a LabelAck on ``acks/<id>`` built as the service
  builds it: accepted once per query id, from the labeler holding a live lease, SKIP included (a
  decline: not trainable, but an answer: it counts in ``labels_total``, the service's
  ``answered``); refused with the QueryBook's reason otherwise (a label published by another
  process than its labeler id's included).

With ``--claim-env-id ID`` (repeatable) the first queries claim these env ids, one each (what a
broken or hostile service might send). Prints ``ready`` once serving, one ``label ...`` line per Label and ``all answered`` when no
query is left.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import threading
import time
from urllib.parse import parse_qsl

import numpy as np

from pbrl.bus import schema as S
from pbrl.bus import validate as V
from pbrl.bus.session import Bus, BusClosed
from pbrl.config import add_bus_arguments, bus_config_from_args
from pbrl.bus.topics import check_name
from reward_service.queries import QueryBook
from reward_service.store import StateStore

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


def parse_parameters(text: str) -> dict[str, str]:
    """``lease_s=S`` (zenoh's own separator ``;`` is accepted as well)."""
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
    parser.add_argument("--lease", type=float, default=60.0, help="a lease without lease_s, s (lease_s)")
    parser.add_argument("--max-lease", type=float, default=900.0, help="cap on a lease, s (max_lease_s)")
    parser.add_argument("--wait-for-labelers", type=int, default=0,
                        help="serve no query until this many labelers are pulling at once")
    parser.add_argument("--claim-env-id", action="append", default=[],
                        help="the env id the next of the first queries claims, repeatable")
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    made = make_queries(args.env, args.queries, args.horizon, args.seed)
    for q, env_id in zip(made, args.claim_env_id):
        q.env_id = env_id
    with tempfile.TemporaryDirectory(prefix="query-server-") as state, \
            Bus(bus_config_from_args(args), args.run, role="reward-service", process_id=args.id) as bus:
        book = QueryBook(StateStore(state))
        book.add(made)
        server = bus.serve(bus.topics.queries_next_all)
        labels = bus.subscribe(bus.topics.labels_all, S.Label, check=V.check_label)
        acks: dict[str, object] = {}
        print("ready", flush=True)
        opened = args.wait_for_labelers == 0
        held: dict[str, tuple[object, float]] = {}   # labeler -> (its pull, when it came), until opened

        def lease_next(request) -> None:
            # reward_service.service.RewardService._hand_out
            params = parse_parameters(str(request.parameters))
            try:
                labeler = bus.topics.queries_next_labeler(str(request.key_expr))
                if params.get("labeler", labeler) != labeler:
                    raise ValueError(f"labeler={params['labeler']!r} does not match the key's labeler id {labeler!r}")
                lease_s = float(params.get("lease_s") or args.lease)
                if not (math.isfinite(lease_s) and lease_s > 0):
                    raise ValueError(f"lease_s must be a number of seconds > 0, not {lease_s}")
            except ValueError as exc:
                request.reply_err(f"queries/next/<labeler id>?lease_s=<seconds>: {exc}".encode())
            else:
                leased = book.lease(labeler, min(lease_s, args.max_lease))
                if leased is not None:
                    bus.reply(request, leased)
            request.drop()

        def hold(request) -> None:
            labeler = str(request.key_expr).rsplit("/", 1)[-1]
            if labeler in held:
                held.pop(labeler)[0].drop()
            held[labeler] = (request, time.monotonic())

        def take_label(got) -> None:
            # reward_service.service.RewardService._take_label
            label = got.msg
            topic_id = got.key.rsplit("/", 1)[-1]
            try:
                check_name("labeler id", topic_id)
            except ValueError:
                return                                   # refused unacknowledged, as the service does
            reason = book.answer(label, topic_id, label.header.source_id).refusal
            ack = S.LabelAck(query_id=label.query_id, labeler_id=topic_id, accepted=not reason,
                             reason=reason, labels_total=book.answered, queue_length=book.queue_length,
                             budget_total=args.budget)
            if topic_id not in acks:
                acks[topic_id] = bus.publisher(bus.topics.acks(topic_id))
            acks[topic_id].put(ack)
            print(f"label {label.query_id} by {label.labeler_id} ({label.teacher}) "
                  f"{S.Choice.Name(label.choice) if label.choice in S.Choice.values() else label.choice} "
                  f"model_version={label.model_version} "
                  f"{'accepted' if not reason else 'refused: ' + reason}", flush=True)
            if not reason and not book.pending:
                print("all answered", flush=True)

        try:
            while not stop.is_set():
                idle = True
                book.release_expired()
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
                    take_label(got)
                if idle:
                    time.sleep(0.002)
        except BusClosed:
            pass
        finally:
            book.store.close()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
