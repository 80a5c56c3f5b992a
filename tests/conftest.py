"""Fixtures that start real processes and always stop them by PID, also when a test fails."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from pbrl.bus.ports import free_port, wait_for_port  # noqa: F401  (the tests import them from here)

REPO = Path(__file__).resolve().parents[1]
# MuJoCo renders headless in every test, as the labeling page does (labeler/render.py), whichever
# test first imports mujoco
os.environ.setdefault("MUJOCO_GL", "egl")


class Processes:
    """Starts commands in their own process groups; ``stop_all`` ends every one of them."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.started: list[subprocess.Popen] = []

    def start(self, *args: str, name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        """``python ARGS...`` (this interpreter)."""
        return self.command([sys.executable, *args], name=name, env=env)

    def command(self, argv: list[str], name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        name = name or f"proc{len(self.started)}"
        out = open(self.log_dir / f"{name}.out", "wb")
        proc = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, cwd=REPO,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )
        proc.log_path = self.log_dir / f"{name}.out"  # type: ignore[attr-defined]
        self.started.append(proc)
        return proc

    def pbrl(self, *args: str, name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        return self.start("-m", "pbrl.cli", *args, name=name, env=env)

    @staticmethod
    def output(proc: subprocess.Popen) -> str:
        return proc.log_path.read_text(errors="replace")  # type: ignore[attr-defined]

    def wait(self, proc: subprocess.Popen, timeout: float) -> int:
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{proc.args} still running after {timeout} s; output:\n{self.output(proc)[-3000:]}"
            ) from None

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> None:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                return
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)

    def stop_all(self) -> None:
        for proc in reversed(self.started):
            self.stop(proc)


@pytest.fixture
def procs(tmp_path):
    p = Processes(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


@pytest.fixture
def run_id() -> str:
    return "t" + uuid.uuid4().hex[:10]


@pytest.fixture
def router(procs):
    """A pbrl router on a free loopback port; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.pbrl("router", "--listen", endpoint, name="router")
    wait_for_port(port)
    return endpoint


# ---------------------------------------------------------------- whole runs (pbrl local)

# a small Pendulum-v1 preference run (about 2 minutes on 2 cores)
TINY = ["--env", "Pendulum-v1", "--steps", "7000", "--budget", "100",
        "--set", "local.rounds=10", "--set", "local.restart_backoff_s=0.5",
        "--set", "learner.sac.hidden=[128,128]", "--set", "learner.sac.batch_size=128",
        "--set", "learner.sac.learning_starts=1000",
        "--set", "learner.eval_every_steps=2000", "--set", "learner.publish_every_updates=200",
        "--set", "reward_service.epochs=30"]


def random_return(env_id: str, episodes: int = 3) -> float:
    """A random policy's mean return on the evaluator's seeds (episode i reset with seed
    10,000 + i, actions drawn from the action space seeded with 10,000), written out here."""
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(10_000)
    returns = []
    for i in range(episodes):
        env.reset(seed=10_000 + i)
        done, total = False, 0.0
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    return sum(returns) / len(returns)


def child_pid(run: str, process_id: str) -> int | None:
    """The PID of the process of ``run`` started with ``--id process_id`` (or ``record``)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv]
        if "pbrl.cli" in args and run in args and (process_id in args or
                                                    (process_id == "recorder" and "record" in args)):
            return int(entry.name)
    return None


def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def accepted_labels(run_dir: Path) -> int:
    """Labels the reward service has made durable: the label records of its journal."""
    from reward_service.store import LABEL, StateStore

    state = run_dir / "state" / "reward-service"
    if not (state / "journal").exists():
        return 0
    return sum(kind == LABEL for kind, _ in StateStore.read_records(state / "journal"))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """The run folder of one finished TINY preference run (pbrl local with local.secure: every
    flow through the router's access control), shared by the tests that only read its log."""
    runs = tmp_path_factory.mktemp("runs")
    done = subprocess.run([sys.executable, "-m", "pbrl.cli", "local", "--runs-dir", str(runs), "--run", "tiny",
                           *TINY, "--method", "pebble", "--set", "reward_service.heldout_fraction=0.25",
                           # as pbrl launch runs: TLS, a certificate per role, the router's ACL
                           "--set", "local.secure=true"],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    (runs / "tiny" / "stdout.txt").write_text(done.stdout)
    return runs / "tiny"


def tensorboard_scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in a TensorBoard log directory: tag -> [(step, value)], read from the event
    files' records (8-byte length, crc, Event protobuf, crc)."""
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(log_dir.glob("events.out.tfevents.*")):
        data, pos = path.read_bytes(), 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack_from("<Q", data, pos)
            event = event_pb2.Event()
            event.ParseFromString(data[pos + 12:pos + 12 + length])
            pos += 12 + length + 4
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out


def netns_unavailable() -> str:
    """Why network namespaces cannot be made here ("" if they can): they need root."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    name = f"pbrl-probe-{uuid.uuid4().hex[:6]}"
    try:
        subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        return f"ip netns add is not permitted here: {getattr(exc, 'stderr', exc)!r}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return ""


def ip(*args: str, ns: str | None = None) -> None:
    """``ip ARGS``, inside network namespace ``ns`` when given."""
    prefix = ["ip", "netns", "exec", ns] if ns else []
    subprocess.run([*prefix, "ip", *args], check=True, capture_output=True)
