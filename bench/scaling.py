"""How the system's cost grows with actors: env steps/s, CPU by role and weight-propagation delay.

    python bench/scaling.py [--env HalfCheetah-v5] [--actors 1,2,4,8] [--seconds 10] [--quick] [--json PATH]

A router, one SAC learner and N actor processes (``--envs-per-actor`` envs each, 1 torch thread a
process, unpinned), for N = 1, 2, 4, 8 (quick: 1); the router and learner stay up, each N gets
fresh actors. The learner updates a little so that it publishes weights often: one gradient update
per 500 consumed env steps (``sac.utd_ratio=0.002``, after 2,000 steps) and new weights after every
update (``publish_every_updates=1``). Measured per N over a window:

- env steps/s the learner consumed, and per actor;
- cores busy by role (router, learner, actors; "other" is load on the machine that is not ours) and
  CPU-seconds per 1,000 env steps by role: the cost of the N-th actor;
- weight-propagation delay: for each policy version v the learner published (PolicyWeights header
  stamp) and each actor, until the first step that actor took with a version >= v. The bench
  subscribes to every chunk (a ring, never pushing back); a step's time is interpolated inside its
  chunk between the stamp of the actor's previous chunk and this one (chunks are 64 steps, so
  ``chunk_period_ms`` is the resolution); ``delay_upper_*`` uses the chunk's own stamp, an upper
  bound. Wall clocks of one kernel, so comparable across processes and namespaces.

With root and ``ip netns``, the same again across two network namespaces joined by a veth pair
(router and learner in one, the actors in the other; the bench reaches the router over a second
veth pair), which puts real TCP over a 1500-MTU link between actors and router instead of loopback.
Otherwise that part is skipped with the reason printed.

Figures are of one shared 2-core machine; compare N against N within a run.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import uuid

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

import numpy as np  # noqa: E402

from bench._common import Cluster, free_port, machine  # noqa: E402
from bench.throughput import Observer, ints, learner_args, system_phase  # noqa: E402
from pbrl.bus.session import Bus  # noqa: E402
from pbrl.config import BusConfig  # noqa: E402

LEARNER_UPDATES = ("--set", "sac.utd_ratio=0.002", "--set", "publish_every_updates=1")
LEARNING_STARTS = 2000


def weight_delays(obs: Observer, ids: list[str], envs: int, since_ns: int, until_ns: int) -> dict:
    """Per (published version in the window, actor): publish -> the first step acted with >= version.

    That step's time is back-extrapolated from the stamp of its chunk (sent right after the chunk's
    last step) at the actor's unblocked pace: a step round takes the 10th percentile of the
    actor's chunk-to-chunk periods / chunk length (an actor waits for flow credits only before a
    chunk's first step). It is held between the previous chunk's stamp and this one."""
    est, upper, periods, unseen, early = [], [], [], 0, 0
    published = sorted({v: t for v, t in obs.published}.items())
    for a in ids:
        chunks = sorted(obs.chunks.get(a, []))
        gaps = [(c[1] - p[1]) for p, c in zip(chunks, chunks[1:]) if c[0] - p[0] == envs]
        if not gaps:
            continue
        periods += gaps
        last = np.array([c[2][-1] if len(c[2]) else -1 for c in chunks])
        for v, tw in published:
            if not since_ns <= tw <= until_ns:
                continue
            k = int(np.argmax(last >= v)) if (last >= v).any() else -1
            if k <= 0 or chunks[k][0] - chunks[k - 1][0] != envs:
                unseen += 1  # not acted on in what we saw, the actor started later, or a chunk lost
                continue
            versions, t_end, t_prev = chunks[k][2], chunks[k][1], chunks[k - 1][1]
            pace = float(np.percentile(gaps, 10)) / len(versions)
            i = int(np.argmax(versions >= v))
            t_act = min(t_end, max(t_prev, t_end - (len(versions) - i) * pace))
            early += t_act < tw
            est.append(max(0.0, (t_act - tw) / 1e6))
            upper.append((t_end - tw) / 1e6)

    def q(xs, p):
        return round(float(np.percentile(xs, p)), 1) if xs else None

    return {"delay_ms_median": q(est, 50), "delay_ms_p90": q(est, 90), "delay_ms_max": q(est, 100),
            "delay_upper_ms_median": q(upper, 50), "delay_samples": len(est), "delay_unseen": unseen,
            "delay_clamped_to_0": int(early), "chunk_period_ms": q([g / 1e6 for g in periods], 50)}


def sweep(cluster: Cluster, obs: Observer, run: str, args, interval: float, label: str,
          actor_prefix=(), actor_connect=None) -> list[dict]:
    rows = []
    for n in args.actors:
        w = system_phase(cluster, obs, run, args.env, f"{label}{n}", n, args.envs_per_actor, None,
                         args.warmup, args.seconds, interval, actor_prefix, actor_connect)
        versions = [v for v, t in obs.published if w["since_ns"] <= t <= w["until_ns"]]
        d = weight_delays(obs, w["actor_ids"], args.envs_per_actor, w["since_ns"],
                          w["until_ns"] - int(1e9))  # versions near the end may not be acted on yet
        row = {"actors": n, "envs_per_actor": args.envs_per_actor,
               "env_steps_per_s": w["env_steps_per_s"],
               "env_steps_per_s_per_actor": round(w["env_steps_per_s"] / n, 1),
               "cores_busy": w["cores_busy"], "cpu_s_per_1k_steps": w["cpu_s_per_1k_steps"],
               "cpu_s_per_1k_steps_by_role": w["cpu_s_per_1k_steps_by_role"],
               "weights_per_s": round(len(set(versions)) / ((w["until_ns"] - w["since_ns"]) / 1e9), 2),
               **d}
        rows.append(row)
        print(f"[{label}] {n} actor(s): {row['env_steps_per_s']} env steps/s, weights delay median "
              f"{row['delay_ms_median']} ms (p90 {row['delay_ms_p90']}, n={row['delay_samples']})", flush=True)
    return rows


def run_loopback(args, interval: float, logs: str) -> list[dict]:
    run = f"sc{os.getpid()}"
    with Cluster(logs) as cluster, Bus(BusConfig(connect=[cluster.endpoint]), run, "bench", "bench") as bus:
        obs = Observer(bus, traj=True)
        obs.pids["router"] = cluster.router.pid
        obs.pids["learner"] = cluster.start(
            "learner", *learner_args(run, args.env, interval, LEARNING_STARTS, LEARNER_UPDATES)).pid
        return sweep(cluster, obs, run, args, interval, "a")


# -- two network namespaces

def netns_unavailable() -> str:
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); this bench runs as uid %d" % os.geteuid()
    name = f"pbrl-probe-{uuid.uuid4().hex[:6]}"
    try:
        subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        return f"ip netns add is not permitted here: {getattr(exc, 'stderr', exc)!r}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return ""


def _ip(*args: str, ns: str | None = None) -> None:
    prefix = ["ip", "netns", "exec", ns] if ns else []
    subprocess.run([*prefix, "ip", *args], check=True, capture_output=True)


def run_netns(args, interval: float, logs: str) -> list[dict]:
    """hub (router, learner) and edge (actors) joined by veth 10.213.9.1/.2; the bench in the root
    namespace reaches the hub over a second veth pair on a /30 of 10.214.X.0 not in use here."""
    tag = uuid.uuid4().hex[:6]
    hub, edge = f"pbrl-bh-{tag}", f"pbrl-be-{tag}"
    used = subprocess.run(["ip", "-o", "-4", "addr"], capture_output=True, text=True).stdout
    x = random.choice([i for i in range(256) if f"10.214.{i}." not in used])
    root_addr, hub_addr = f"10.214.{x}.1", f"10.214.{x}.2"
    for ns in (hub, edge):
        subprocess.run(["ip", "netns", "add", ns], check=True, capture_output=True)
    try:
        _ip("link", "add", f"bh{tag}", "type", "veth", "peer", "name", f"be{tag}")
        _ip("link", "set", f"bh{tag}", "netns", hub)
        _ip("link", "set", f"be{tag}", "netns", edge)
        _ip("link", "add", f"br{tag}", "type", "veth", "peer", "name", f"bo{tag}")
        _ip("link", "set", f"bo{tag}", "netns", hub)
        _ip("addr", "add", f"{root_addr}/30", "dev", f"br{tag}")
        _ip("link", "set", f"br{tag}", "up")
        for ns, dev, addr in ((hub, f"bh{tag}", "10.213.9.1/24"), (edge, f"be{tag}", "10.213.9.2/24"),
                              (hub, f"bo{tag}", f"{hub_addr}/30")):
            _ip("addr", "add", addr, "dev", dev, ns=ns)
            _ip("link", "set", dev, "up", ns=ns)
        for ns in (hub, edge):
            _ip("link", "set", "lo", "up", ns=ns)
        port = free_port()
        in_hub, in_edge = ["ip", "netns", "exec", hub], ["ip", "netns", "exec", edge]
        run = f"sn{os.getpid()}"
        with Cluster(logs, endpoint=f"tcp/{hub_addr}:{port}", listen=f"tcp/0.0.0.0:{port}",
                     router_prefix=in_hub) as cluster, \
                Bus(BusConfig(connect=[cluster.endpoint]), run, "bench", "bench") as bus:
            obs = Observer(bus, traj=True)
            obs.pids["router"] = cluster.router.pid
            obs.pids["learner"] = cluster.start(
                "learner", *learner_args(run, args.env, interval, LEARNING_STARTS, LEARNER_UPDATES),
                prefix=in_hub, connect=f"tcp/127.0.0.1:{port}").pid
            return sweep(cluster, obs, run, args, interval, "n", in_edge, f"tcp/10.213.9.1:{port}")
    finally:
        for ns in (hub, edge):  # the veth pairs go with them
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--actors", type=ints, default=[1, 2, 4, 8])
    parser.add_argument("--envs-per-actor", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=10, help="measuring window of each N")
    parser.add_argument("--warmup", type=float, default=3)
    parser.add_argument("--no-netns", action="store_true", help="skip the two-namespace part")
    parser.add_argument("--quick", action="store_true", help="N = 1 on loopback and across namespaces")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.quick:
        args.actors, args.seconds, args.warmup = [1], 2.0, 0.3
    interval = 0.5 if args.seconds < 5 else 1.0
    logs = tempfile.mkdtemp(prefix="pbrl-scaling-")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    loopback = run_loopback(args, interval, logs)
    netns_rows, skipped = None, netns_unavailable() if not args.no_netns else "--no-netns"
    if skipped:
        print(f"two network namespaces: skipped: {skipped}", flush=True)
    else:
        if args.quick:
            args.actors = [1]
        netns_rows = run_netns(args, interval, logs)
    result = {
        "env": args.env, "envs_per_actor": args.envs_per_actor, "torch_threads": 1,
        "quick": args.quick, "seconds": args.seconds, "warmup_s": args.warmup,
        "learner": f"SAC, utd_ratio 0.002 after {LEARNING_STARTS} steps, weights after every update",
        "loopback": loopback, "netns": netns_rows, "netns_skipped": skipped or None,
        "machine": machine(), "logs": logs,
    }
    for name in ("loopback", "netns"):
        if result[name]:
            print_table(name, result[name])
    print(json.dumps(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


def print_table(name: str, rows: list[dict]) -> None:
    print(f"\n{name}: actors | env steps/s (per actor) | cores busy router/learner/actors/other | "
          "CPU-ms per 1k steps router/learner/actors | weights/s | delay median/p90/max ms (upper median) | chunk period ms")
    for r in rows:
        c, k = r["cores_busy"], r["cpu_s_per_1k_steps_by_role"] or {}
        ms = {role: round(1000 * v, 1) for role, v in k.items()}
        print(f"{r['actors']} | {r['env_steps_per_s']} ({r['env_steps_per_s_per_actor']}) | "
              f"{c['router']}/{c['learner']}/{c['actors']}/{c['other']} | "
              f"{ms.get('router')}/{ms.get('learner')}/{ms.get('actors')} | {r['weights_per_s']} | "
              f"{r['delay_ms_median']}/{r['delay_ms_p90']}/{r['delay_ms_max']} ({r['delay_upper_ms_median']}) | "
              f"{r['chunk_period_ms']}")


if __name__ == "__main__":
    main()
