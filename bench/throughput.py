"""Env steps/s of the distributed system against the same stepping without it, on the same cores.

    python bench/throughput.py [--env HalfCheetah-v5] [--seconds 20] [--slice 5] [--quick] [--json PATH]

Both sides use 1 torch thread a process, the SAC policy 256x256 of pbrl.nets.policy (one batched
``act`` call a step for all of a process's envs, ExplorationType.RANDOM) and envs from pbrl.envs.

1. System vs bare, per N actors (default N = 1, 2, 4, 4 envs each): the system is a router, a
   learner that only consumes (learning_starts beyond the run: it decodes, checks and buffers every
   chunk and grants flow credits, no updates) and N actor processes; bare is N multiprocessing
   processes stepping the same envs with the same policy and no bus. Every process of both sides is
   pinned (sched_setaffinity, every thread) to the same CPUs: the first min(N, available) of this
   process's CPUs (the bench itself runs on the others, if any). The two sides take turns of
   ``--slice`` seconds (router, learner and actors paused with SIGSTOP while the bare processes
   step) until each has had ``--seconds``, so that load from other work on the machine falls on
   both alike. Figure: env steps/s the learner consumed ÷ the bare processes' steps/s. Goal >= 0.90.
   Also the CPU cost: CPU-seconds per 1,000 env steps of all system processes (router, learner,
   actors) and of the bare ones; ``cpu_ratio`` = bare ÷ system of that (the ratio of env steps
   per CPU-second), and the cores busy with work that is not ours ("other", from /proc/stat) on
   those CPUs while each side ran. On a machine shared with other work the wall-clock ratio is
   unreliable (the scheduler gives N+2 system processes a larger share against other load than N
   bare ones); ``cpu_ratio`` is not fooled by that.
2. The actor's batched inference: one actor with 1, 4, 16 envs (the system pinned to 1 CPU):
   env steps/s on that core and per CPU-second of the actor process, against the 1-env rate.
   Goal >= 2x at 16 envs. The bare process with the same envs is measured beside it.

SAC gradient updates are not measured here: bench/sac_update.py measures them. Weight propagation
and scaling to more actors (also across network namespaces): bench/scaling.py.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:1] = [REPO]  # the repository root, not bench/ (see bench/_common.py)

import numpy as np  # noqa: E402

from bench._common import Cluster, cpu_seconds, machine, pin  # noqa: E402
from pbrl.bus import schema as S  # noqa: E402
from pbrl.bus import topics as T  # noqa: E402
from pbrl.bus.session import Bus  # noqa: E402
from pbrl.config import BusConfig  # noqa: E402

POLICY_HIDDEN = [256, 256]
CPUS = sorted(os.sched_getaffinity(0))  # the CPUs this bench may use, before it pins anything


def busy_seconds(cpus: list[int]) -> float:
    """CPU seconds the kernel counts as busy (anything but idle and iowait, steal included) on
    ``cpus`` since boot: less our processes' CPU, the load other work put on them."""
    busy = 0
    with open("/proc/stat") as f:
        for line in f:
            name, *ticks = line.split()
            if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cpus:
                t = [int(x) for x in ticks]
                busy += sum(t) - t[3] - t[4] - (t[8] + t[9] if len(t) > 9 else 0)  # less guest (in user)
    return busy / os.sysconf("SC_CLK_TCK")


# -- the bare side: processes stepping envs with the policy, no bus

def bare_worker(env_id: str, max_envs: int, seed: int, commands, results) -> None:
    """Builds ``max_envs`` envs and the policy, then per command steps the first n of them."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from pbrl import envs
    from pbrl.nets.policy import act, build_policy, spec_for_env

    torch.set_num_threads(1)
    es = [envs.make(env_id) for _ in range(max_envs)]
    policy = build_policy(spec_for_env(es[0], "sac", POLICY_HIDDEN))
    obs = [e.reset(seed=seed * 1000 + i)[0] for i, e in enumerate(es)]
    low, high = es[0].action_space.low, es[0].action_space.high
    results.put(("ready", seed))
    while (cmd := commands.get()) is not None:
        n, cpus, start_at, warm_s, measure_s = cmd
        pin(os.getpid(), cpus)
        time.sleep(max(0.0, start_at - time.time()))

        def run(seconds: float) -> int:
            steps, end = 0, time.perf_counter() + seconds
            while time.perf_counter() < end:
                batch = np.stack(obs[:n]).astype(np.float32)
                with set_exploration_type(ExplorationType.RANDOM):
                    actions, _ = act(policy, batch)
                for i in range(n):
                    o, _, term, trunc, _ = es[i].step(np.clip(actions[i], low, high))
                    obs[i] = es[i].reset()[0] if term or trunc else o
                steps += n
            return steps

        run(warm_s)
        t0, c0 = time.perf_counter(), time.process_time()
        steps = run(measure_s)
        results.put(("done", seed, steps, time.perf_counter() - t0, time.process_time() - c0))


class BarePool:
    """``workers`` spawned processes, started once; a phase uses the first k of them."""

    def __init__(self, env_id: str, workers: int, max_envs: int):
        ctx = mp.get_context("spawn")
        self.results = ctx.Queue()
        self.commands = [ctx.Queue() for _ in range(workers)]
        self.procs = [ctx.Process(target=bare_worker, args=(env_id, max_envs, i, q, self.results),
                                  daemon=True) for i, q in enumerate(self.commands)]
        for p in self.procs:
            p.start()
        self._ready = 0

    def wait_ready(self, timeout: float = 120) -> None:
        while self._ready < len(self.procs):
            kind, *_ = self.results.get(timeout=timeout)
            self._ready += kind == "ready"

    def run_slice(self, workers: int, envs: int, cpus: list[int], warm_s: float, measure_s: float) -> dict:
        """The first ``workers`` step ``envs`` envs each on ``cpus``: warm-up, then a measured slice.
        Returns per-worker steps/wall/cpu and the load on ``cpus`` that was not theirs."""
        self.wait_ready()
        start_at = time.time() + 0.05
        for q in self.commands[:workers]:
            q.put((envs, cpus, start_at, warm_s, measure_s))
        time.sleep(max(0.0, start_at + warm_s - time.time()))
        t0, busy0 = time.monotonic(), busy_seconds(cpus)
        rows = [self.results.get(timeout=measure_s + 60) for _ in range(workers)]
        wall, busy = time.monotonic() - t0, busy_seconds(cpus) - busy0
        cpu = sum(r[4] for r in rows)
        return {"workers": {r[1]: r[2:] for r in rows}, "wall": wall, "other": max(0.0, busy - cpu)}

    @staticmethod
    def summary(slices: list[dict]) -> dict:
        per_worker: dict[int, list[float]] = {}
        for sl in slices:
            for w, (steps, wall, cpu) in sl["workers"].items():
                acc = per_worker.setdefault(w, [0, 0.0, 0.0])
                acc[0] += steps
                acc[1] += wall
                acc[2] += cpu
        steps = sum(a[0] for a in per_worker.values())
        cpu = sum(a[2] for a in per_worker.values())
        wall = sum(sl["wall"] for sl in slices)
        return {"env_steps_per_s": round(sum(a[0] / a[1] for a in per_worker.values()), 1),
                "cpu_s_per_1k_steps": round(1000 * cpu / steps, 3) if steps else None,
                "cores_busy": {"bare": round(cpu / wall, 3),
                               "other": round(sum(sl["other"] for sl in slices) / wall, 3)},
                "measured_s": round(wall, 1)}

    def close(self) -> None:
        for q in self.commands:
            q.put(None)
        for p in self.procs:
            p.join(5)
            if p.is_alive():
                p.kill()


# -- the system side

class Observer:
    """The bench's own bus client: metrics of every role (and, with ``traj``, every trajectory
    chunk's header and policy versions and every published weights' version and time). On each
    learner metrics message it snapshots the CPU seconds of the processes in ``pids``."""

    def __init__(self, bus: Bus, traj: bool = False):
        self.metrics = bus.subscribe(bus.topics.key(T.METRICS_ALL), S.Metrics, capacity=4096)
        self.samples: dict[str, list[tuple[float, int, dict]]] = {}  # id -> (monotonic, stamp_ns, values)
        self.snapshots: list[tuple[float, int, float, dict[str, float]]] = []  # learner metrics + CPU
        self.pids: dict[str, int] = {"bench": os.getpid()}
        self.cpus: list[int] = CPUS  # whose foreign load to report
        self.bench_on_cpus = True     # whether this process runs on them too
        self.traj = bus.inbox(bus.topics.traj_all, capacity=8192, ring=True) if traj else None
        self.weights = bus.inbox(bus.topics.policy_weights, capacity=256, ring=True) if traj else None
        self.chunks: dict[str, list[tuple[int, int, np.ndarray]]] = {}  # actor -> (seq, stamp_ns, versions)
        self.published: list[tuple[int, int]] = []  # (version, stamp_ns) of policy/weights

    def cpu(self) -> dict[str, float]:
        out = {"_busy": busy_seconds(self.cpus)}
        for name, pid in self.pids.items():
            try:
                out[name] = cpu_seconds(pid)
            except (FileNotFoundError, ProcessLookupError):
                pass
        return out

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            got = self.metrics.get(timeout=0.01)
            while got is not None:
                now = time.monotonic()
                pid = got.key.rsplit("/", 1)[1]
                values = dict(got.msg.values)
                self.samples.setdefault(pid, []).append((now, got.msg.header.stamp_ns, values))
                if got.msg.role == "learner" and "updates_per_s" in values:  # a measuring window's end
                    self.snapshots.append((now, got.msg.header.stamp_ns, values["env_steps"], self.cpu()))
                got = self.metrics.get(timeout=0)
            if self.traj is not None:
                for sample in self.traj.drain(1 << 20):
                    chunk = S.decode(sample.payload.to_bytes(), S.TrajectoryChunk)
                    if chunk.env_index == 0:
                        self.chunks.setdefault(chunk.header.source_id, []).append(
                            (chunk.header.seq, chunk.header.stamp_ns,
                             S.unpack(chunk.policy_version).copy()))
                for sample in self.weights.drain(1 << 20):
                    w = S.decode(sample.payload.to_bytes(), S.PolicyWeights)
                    self.published.append((int(w.version), w.header.stamp_ns))
            if time.monotonic() >= end:
                return

    def wait_for(self, ids: list[str], timeout: float) -> None:
        """Until every process in ``ids`` has reported metrics with env steps > 0."""
        deadline = time.monotonic() + timeout
        while not all(any(v.get("env_steps", 0) > 0 for _, _, v in self.samples.get(i, [])) for i in ids):
            if time.monotonic() > deadline:
                raise RuntimeError(f"actors {ids} did not report stepping within {timeout:.0f} s")
            self.pump(0.1)

    def next_snapshot(self, timeout: float = 15) -> tuple:
        """Wait for the learner's next metrics message; its snapshot is taken on arrival."""
        self.pump(0)  # anything queued first: those snapshots were taken late
        n = len(self.snapshots)
        deadline = time.monotonic() + timeout
        while len(self.snapshots) == n:
            if time.monotonic() > deadline:
                raise RuntimeError(f"no learner metrics for {timeout:.0f} s")
            self.pump(0)
        return self.snapshots[-1]

    def rates(self, pairs: list[tuple[tuple, tuple]]) -> dict:
        """Rates over spans between two learner snapshots (summed over the spans): env steps the
        learner consumed per second of its clock, and CPU by role per bench second."""
        wall = span = consumed = 0.0
        cpu: dict[str, float] = {}
        for (m0, st0, steps0, cpu0), (m1, st1, steps1, cpu1) in pairs:
            wall += m1 - m0
            span += (st1 - st0) / 1e9
            consumed += steps1 - steps0
            for k in cpu1:
                if k in cpu0:
                    cpu[k] = cpu.get(k, 0.0) + cpu1[k] - cpu0[k]
        busy = cpu.pop("_busy")
        bench = cpu.pop("bench", 0.0)
        roles = {"router": cpu.get("router", 0.0), "learner": cpu.get("learner", 0.0),
                 "actors": sum(v for k, v in cpu.items() if k not in ("router", "learner"))}
        total = sum(roles.values())
        roles["bench"] = bench  # this observer: not counted in the system's cost
        # not ours: other work on these CPUs
        roles["other"] = max(0.0, busy - total - (bench if self.bench_on_cpus else 0.0))
        return {
            "env_steps_per_s": round(consumed / span, 1),
            "cpu_s_per_1k_steps": round(1000 * total / consumed, 3) if consumed else None,
            "cores_busy": {k: round(v / wall, 3) for k, v in roles.items()},
            "cpu_s_per_1k_steps_by_role": ({k: round(1000 * v / consumed, 4) for k, v in roles.items()
                                            if k not in ("other", "bench")} if consumed else None),
            "actor_steps_per_cpu_s": round(consumed / roles["actors"], 1) if roles["actors"] else None,
            "measured_s": round(wall, 1),
        }

    def window(self, since: float, until: float) -> dict:
        """Rates between the first and the last learner snapshot in [since, until] (bench time)."""
        snaps = [s for s in self.snapshots if since <= s[0] <= until]
        if len(snaps) < 2:
            raise RuntimeError(f"{len(snaps)} learner metrics in the measuring window; need 2")
        return self.rates([(snaps[0], snaps[-1])]) | {"since_ns": snaps[0][1], "until_ns": snaps[-1][1]}


def issue_certs(logs: str, configs: list[tuple[int, int]]) -> str:
    """A run CA and the certificates of every process the phases start (their ids as
    system_phase names them), for the router's access control."""
    from pbrl.security import certs as C

    certdir = os.path.join(logs, "certs")
    C.init(certdir)
    C.issue(certdir, "router", "router", ["127.0.0.1"])
    C.issue(certdir, "learner", "learner")
    C.issue(certdir, "observer", "bench")
    for n, e in configs:
        for i in range(n):
            C.issue(certdir, "actor", f"a{n}x{e}-{i}")
    return certdir


def learner_args(run: str, env_id: str, interval: float, learning_starts: int = 10**9,
                 extra: tuple[str, ...] = ()) -> list[str]:
    """A SAC learner without evaluations that, by default, consumes and never updates."""
    return ["learner", "--run", run, "--algo", "sac", "--env", env_id,
            "--set", f"metrics_interval_s={interval}", "--set", "eval_every_steps=0",
            "--set", f"sac.learning_starts={learning_starts}", "--set", "sac.buffer_size=100000", *extra]


def signal_groups(procs, sig: int) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, sig)


def stop(procs) -> None:
    signal_groups(procs, signal.SIGCONT)  # a stopped process acts on SIGTERM only when continued
    signal_groups(procs, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def system_phase(cluster: Cluster, obs: Observer, run: str, env_id: str, tag: str, actors: int,
                 envs: int, cpus: list[int] | None, warm_s: float, measure_s: float, interval: float,
                 actor_prefix=(), actor_connect: str | None = None, bare=None, slice_metrics: int = 4) -> dict:
    """Start ``actors`` actor processes, wait until they step, (pin everything to ``cpus``), warm
    up, measure; the actors are stopped again.

    Without ``bare``: one window of ``measure_s``. With ``bare(warm_s, measure_s)`` (one slice of
    the bare side): the two take turns, so that changing load from elsewhere falls on both
    alike: a system slice runs from one learner metrics message to the ``slice_metrics``-th after
    it, then every system process (router, learner, actors) is paused (SIGSTOP) while the bare
    processes step as long, and so on until each side has had ``measure_s``. Each side runs one
    metrics interval unmeasured after each switch. Where ``cpus`` leaves
    CPUs free, this bench itself runs on those."""
    everything = CPUS
    for name in ("router", "learner"):
        pin(obs.pids[name], everything)
    core = [p for p in cluster.procs if p.pid in (obs.pids["router"], obs.pids["learner"])]
    ids = [f"{tag}-{i}" for i in range(actors)]
    started = time.monotonic()
    procs = [cluster.start(a, "actor", "--run", run, "--id", a, "--env", env_id, "--num-envs", str(envs),
                           "--seed", str(i), "--seed-steps", "0", "--set", f"metrics_interval_s={interval}",
                           prefix=actor_prefix, connect=actor_connect)
             for i, a in enumerate(ids)]
    try:
        for a, p in zip(ids, procs):
            obs.pids[a] = p.pid
        obs.wait_for(ids, timeout=120)
        startup = time.monotonic() - started
        obs.cpus = cpus or everything
        if cpus is not None:
            for name, pid in obs.pids.items():
                if name != "bench":
                    pin(pid, cpus)
            rest = [c for c in everything if c not in cpus]
            pin(os.getpid(), rest or everything)
            obs.bench_on_cpus = not rest
        obs.pump(warm_s)
        info = {"actor_ids": ids, "startup_s": round(startup, 1)}
        if bare is None:
            since = time.monotonic()
            obs.pump(measure_s + interval)
            return obs.window(since, time.monotonic()) | info
        slice_s = slice_metrics * interval
        rounds = max(1, round(measure_s / slice_s))
        spans, slices = [], []
        signal_groups(procs, signal.SIGSTOP)
        signal_groups(core, signal.SIGSTOP)
        bare(warm_s, 0.0)  # the bare side's warm-up
        for _ in range(rounds):
            signal_groups(core, signal.SIGCONT)
            obs.next_snapshot()  # the learner is back (its overdue metrics)
            signal_groups(procs, signal.SIGCONT)
            a = obs.next_snapshot()  # one metrics interval later: the actors have settled
            for _ in range(slice_metrics):
                b = obs.next_snapshot()
            signal_groups(procs, signal.SIGSTOP)
            signal_groups(core, signal.SIGSTOP)
            spans.append((a, b))
            slices.append(bare(interval, slice_s))  # as long to settle, then measured
        return {"system": obs.rates(spans) | info | {"slices": rounds}, "bare": BarePool.summary(slices)}
    finally:
        signal_groups(core, signal.SIGCONT)
        stop(procs)
        for a in ids:
            obs.pids.pop(a, None)
        for name in ("router", "learner"):  # idle until the next phase: off the pinned CPUs' back
            pin(obs.pids[name], everything)
        pin(os.getpid(), everything)
        obs.bench_on_cpus = True


def cpu_sets(n: int, explicit: list[int] | None) -> list[int]:
    allowed = explicit or CPUS
    return allowed[:max(1, min(n, len(allowed)))]


def ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--seconds", type=float, default=20, help="measured seconds of each side per phase")
    parser.add_argument("--warmup", type=float, default=3, help="stepping before each window")
    parser.add_argument("--actors", type=ints, default=[1, 2, 4], help="N for part 1 (default 1,2,4)")
    parser.add_argument("--envs-per-actor", type=int, default=4)
    parser.add_argument("--batch-envs", type=ints, default=[1, 4, 16], help="envs for part 2 (default 1,4,16)")
    parser.add_argument("--cpus", type=ints, help="CPUs to pin to (default: this process's)")
    parser.add_argument("--slice", type=float, default=5.0, help="measured seconds of one turn of each side")
    parser.add_argument("--quick", action="store_true", help="N=1, envs 1 and 4, one turn of 1 s each")
    parser.add_argument("--secure", action="store_true",
                        help="the system with per-role certificates, TLS and the router's access "
                             "control (pbrl certs, pbrl router --acl), as pbrl launch runs it")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.quick:
        args.seconds, args.slice, args.warmup, args.actors, args.batch_envs = 1.0, 1.0, 0.3, [1], [1, 4]
    interval = 0.5
    logs = tempfile.mkdtemp(prefix="pbrl-throughput-")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    # (actors, envs per actor) of every phase, each measured on the system and bare
    configs = [(1, e) for e in args.batch_envs] + [(n, args.envs_per_actor) for n in args.actors]
    configs = list(dict.fromkeys(configs))
    pool = BarePool(args.env, max(n for n, _ in configs), max(e for _, e in configs))
    run = f"tp{os.getpid()}"
    measured: dict[tuple[int, int], dict] = {}
    try:
        certs = issue_certs(logs, configs) if args.secure else None
        with Cluster(logs, certs=certs) as cluster, \
                Bus(BusConfig(connect=[cluster.endpoint], certs=certs or ""), run,
                    "observer" if certs else "bench", "bench") as bus:
            obs = Observer(bus)
            obs.pids["router"] = cluster.router.pid
            obs.pids["learner"] = cluster.start("learner", *learner_args(run, args.env, interval)).pid
            pool.wait_ready()
            for n, e in configs:
                cpus = cpu_sets(n, args.cpus)

                def bare_slice(warm_s, measure_s, n=n, e=e, cpus=cpus):
                    return pool.run_slice(n, e, cpus, warm_s, measure_s)

                both = system_phase(cluster, obs, run, args.env, f"a{n}x{e}", n, e, cpus,
                                    args.warmup, args.seconds, interval, bare=bare_slice,
                                    slice_metrics=max(1, round(args.slice / interval)))
                system, bare = both["system"], both["bare"]
                measured[(n, e)] = {"actors": n, "envs_per_actor": e, "cpus": cpus,
                                    "system": system, "bare": bare}
                print(f"measured {n} actor(s) x {e} envs on CPUs {cpus}: system "
                      f"{system['env_steps_per_s']}, bare {bare['env_steps_per_s']} env steps/s", flush=True)
    finally:
        pool.close()

    env_rows = []
    for n in args.actors:
        m = measured[(n, args.envs_per_actor)]
        s, b = m["system"], m["bare"]
        env_rows.append({
            "actors": n, "envs_per_actor": args.envs_per_actor, "cpus": m["cpus"],
            "system_env_steps_per_s": s["env_steps_per_s"],
            "bare_env_steps_per_s": b["env_steps_per_s"],
            "ratio": round(s["env_steps_per_s"] / b["env_steps_per_s"], 3) if b["env_steps_per_s"] else None,
            "system_cpu_s_per_1k_steps": s["cpu_s_per_1k_steps"], "bare_cpu_s_per_1k_steps": b["cpu_s_per_1k_steps"],
            # env steps per CPU-second, system ÷ bare: the ratio with the CPU others took out
            "cpu_ratio": (round(b["cpu_s_per_1k_steps"] / s["cpu_s_per_1k_steps"], 3)
                          if s["cpu_s_per_1k_steps"] and b["cpu_s_per_1k_steps"] else None),
            "system_cores_busy": s["cores_busy"], "bare_cores_busy": b["cores_busy"],
        })
    base = measured.get((1, args.batch_envs[0]))
    batch_rows = []
    for e in args.batch_envs:
        m = measured[(1, e)]
        s, b = m["system"], m["bare"]
        batch_rows.append({
            "envs": e, "cpus": m["cpus"],
            "system_env_steps_per_s": s["env_steps_per_s"],
            "actor_env_steps_per_cpu_s": s["actor_steps_per_cpu_s"],
            "bare_env_steps_per_s": b["env_steps_per_s"],
            "bare_env_steps_per_cpu_s": round(1000 / b["cpu_s_per_1k_steps"], 1) if b["cpu_s_per_1k_steps"] else None,
            "speedup_vs_first": round(s["env_steps_per_s"] / base["system"]["env_steps_per_s"], 2),
            "actor_cpu_speedup_vs_first": (round(s["actor_steps_per_cpu_s"] / base["system"]["actor_steps_per_cpu_s"], 2)
                                           if s["actor_steps_per_cpu_s"] and base["system"]["actor_steps_per_cpu_s"] else None),
            "bare_speedup_vs_first": round(b["env_steps_per_s"] / base["bare"]["env_steps_per_s"], 2),
            "system_cores_busy": s["cores_busy"], "bare_cores_busy": b["cores_busy"],
        })
    result = {
        "env": args.env, "policy": f"sac {POLICY_HIDDEN}", "torch_threads": 1,
        "quick": args.quick, "secure": args.secure, "seconds": args.seconds, "slice_s": args.slice,
        "warmup_s": args.warmup,
        "pinning": "every thread of router, learner, actors and bare processes to the first "
                   "min(N, available) CPUs via sched_setaffinity, during warm-up and measuring; "
                   "this bench on the other CPUs where there are any",
        "method": "system and bare take turns of slice_s (the system paused with SIGSTOP while "
                  "bare steps), seconds measured a side; system steps = the learner's consumed",
        "env_steps": env_rows, "env_steps_goal": 0.90,
        "batching": batch_rows, "batching_goal": 2.0,
        "updates": "not measured here: bench/sac_update.py",
        "machine": machine(), "logs": logs,
    }
    print_tables(result)
    print(json.dumps(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


def print_tables(r: dict) -> None:
    print(f"\n{r['env']}, {r['policy']}, {r['seconds']} s a side in turns of {r['slice_s']} s, {r['machine']}")
    print("actors x envs | CPUs | system steps/s | bare steps/s | ratio | CPU-s/1k steps sys/bare (bare÷sys) "
          "| cores busy: router/learner/actors/other ; bare/other")
    for x in r["env_steps"]:
        c, b = x["system_cores_busy"], x["bare_cores_busy"]
        print(f"{x['actors']} x {x['envs_per_actor']} | {x['cpus']} | {x['system_env_steps_per_s']} | "
              f"{x['bare_env_steps_per_s']} | {x['ratio']} | {x['system_cpu_s_per_1k_steps']} / "
              f"{x['bare_cpu_s_per_1k_steps']} ({x['cpu_ratio']}) | {c['router']}/{c['learner']}/"
              f"{c['actors']}/{c['other']} ; {b['bare']}/{b['other']}")
    print("envs (1 actor, 1 CPU) | system steps/s | actor steps per CPU-s | bare steps/s | x first (sys / actor CPU / bare)")
    for x in r["batching"]:
        print(f"{x['envs']} | {x['system_env_steps_per_s']} | {x['actor_env_steps_per_cpu_s']} | "
              f"{x['bare_env_steps_per_s']} | {x['speedup_vs_first']} / {x['actor_cpu_speedup_vs_first']} / "
              f"{x['bare_speedup_vs_first']}")


if __name__ == "__main__":
    main()
