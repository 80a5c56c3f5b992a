"""What TLS with per-role certificates and the router's access control cost per message.

    python bench/transport_security.py [--seconds 20] [--slice 2] [--bytes 49152] [--quick] [--json PATH]

Two routers run side by side: one plain (tcp/), one as pbrl launch runs it (pbrl router --acl:
mutual TLS, zenoh's access control of pbrl/security/acl.py). Through each, an actor-identity session of
this process puts chunk-sized payloads on ``traj/actor-0`` through pbrl's cached publisher (as the
actor does), and a learner-identity session receives them. The two take turns of ``--slice``
seconds until each has had ``--seconds``; the figure is CPU-seconds (this process and the router)
per 1,000 messages received, and messages/s, with the ratio secure / plain from the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]

from bench._common import Cluster, cpu_seconds, machine  # noqa: E402
from pbrl.security import certs as C  # noqa: E402
from pbrl.bus.session import CACHE_CHUNKS, Bus  # noqa: E402
from pbrl.config import BusConfig  # noqa: E402

RUN = "transport"


class Side:
    def __init__(self, name: str, logs: str, certs: str | None):
        self.name = name
        self.cluster = Cluster(os.path.join(logs, name), certs=certs)
        cfg = BusConfig(connect=[self.cluster.endpoint], certs=certs or "")
        self.sub_bus = Bus(cfg, RUN, "learner", "learner")
        self.pub_bus = Bus(cfg, RUN, "actor", "actor-0")
        self.inbox = self.sub_bus.inbox(self.sub_bus.topics.traj_all, capacity=64)
        self.pub = self.pub_bus.publisher(self.pub_bus.topics.traj("actor-0"), cache=CACHE_CHUNKS)
        self.messages = 0
        self.cpu_s = 0.0
        self.wall_s = 0.0

    def run(self, seconds: float, payload: bytes, measure: bool) -> None:
        start_cpu = time.process_time() + cpu_seconds(self.cluster.router.pid)
        start = time.monotonic()
        got = 0
        while time.monotonic() - start < seconds:
            self.pub.put_raw(payload)
            got += len(self.inbox.drain(64))
        while self.inbox.get(timeout=0.2) is not None:   # what is still on the way
            got += 1
        if measure:
            self.messages += got
            self.wall_s += time.monotonic() - start
            self.cpu_s += time.process_time() + cpu_seconds(self.cluster.router.pid) - start_cpu

    def result(self) -> dict:
        return {"messages": self.messages, "messages_per_s": round(self.messages / self.wall_s, 1),
                "cpu_s_per_1k_messages": round(1000 * self.cpu_s / self.messages, 4)}

    def close(self) -> None:
        self.pub.close()
        self.inbox.close()
        self.pub_bus.close()
        self.sub_bus.close()
        self.cluster.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds of each side")
    p.add_argument("--slice", type=float, default=2.0, help="seconds of one turn")
    p.add_argument("--bytes", type=int, default=48 << 10, help="payload size (a HalfCheetah chunk)")
    p.add_argument("--quick", action="store_true", help="2 turns of 0.5 s each")
    p.add_argument("--json")
    args = p.parse_args()
    if args.quick:
        args.seconds, args.slice = 1.0, 0.5
    logs = tempfile.mkdtemp(prefix="pbrl-transport-")
    certs = os.path.join(logs, "certs")
    C.init(certs)
    for role, pid, hosts in (("router", "router", ["127.0.0.1"]), ("learner", "learner", []),
                             ("actor", "actor-0", [])):
        C.issue(certs, role, pid, hosts)
    for name in ("plain", "secure"):
        os.makedirs(os.path.join(logs, name))
    payload = os.urandom(args.bytes)
    sides = [Side("plain", logs, None), Side("secure", logs, certs)]
    try:
        for side in sides:
            side.run(1.0, payload, measure=False)   # warm up
        turns = max(1, round(args.seconds / args.slice))
        for _ in range(turns):
            for side in sides:
                side.run(args.slice, payload, measure=True)
    finally:
        for side in sides:
            side.close()
    plain, secure = sides[0].result(), sides[1].result()
    result = {"bytes": args.bytes, "seconds": args.seconds, "slice_s": args.slice, "quick": args.quick,
              "plain": plain, "secure": secure,
              "cpu_ratio_secure_over_plain": round(secure["cpu_s_per_1k_messages"] / plain["cpu_s_per_1k_messages"], 3),
              "rate_ratio_secure_over_plain": round(secure["messages_per_s"] / plain["messages_per_s"], 3),
              "machine": machine()}
    print(f"{args.bytes} B messages: plain {plain['messages_per_s']}/s, {plain['cpu_s_per_1k_messages']} "
          f"CPU-s per 1k; secure {secure['messages_per_s']}/s, {secure['cpu_s_per_1k_messages']} CPU-s per 1k; "
          f"secure/plain CPU {result['cpu_ratio_secure_over_plain']}, rate {result['rate_ratio_secure_over_plain']}")
    print(json.dumps(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
