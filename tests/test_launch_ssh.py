"""`pbrl launch` over real ssh: Debian's sshd, started by the test inside a network namespace (the
"remote host"), key authentication only, and ``BatchMode``. The roles start on the remote side,
their output comes back into the launching side's logs, Ctrl-C and the end of the run stop them
there, and a dropped ssh connection is reported and its role restarted (the process it left
running there stopped first).

The remote host shares this machine's filesystem, so its workdir is this checkout and its python
this interpreter; `pbrl launch` itself runs in a second namespace joined to it by a veth pair."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml

from conftest import free_port, ip, netns_unavailable

REPO = Path(__file__).resolve().parents[1]
SSHD = "/usr/sbin/sshd"
HUB_ADDR, REMOTE_ADDR = "10.213.11.1", "10.213.11.2"


def _unavailable() -> str:
    if not Path(SSHD).exists():
        return f"{SSHD} is missing (apt-get install openssh-server)"
    for tool in ("ssh", "ssh-keygen", "ip"):
        if shutil.which(tool) is None:
            return f"{tool} is missing (apt-get install openssh-client iproute2)"
    return netns_unavailable()


def ns_pids(ns: str) -> set[int]:
    out = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout
    return {int(p) for p in out.split()}


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.fixture
def ssh_host(tmp_path, run_id):
    """Namespaces hub (HUB_ADDR, where `pbrl launch` runs) and remote (REMOTE_ADDR, where sshd
    listens on a free port, taking only the ed25519 key made here); yields how to reach it. Ends
    every process in both namespaces and removes them and the run's pidfiles."""
    reason = _unavailable()
    if reason:
        pytest.skip(reason)
    tag = uuid.uuid4().hex[:6]
    hub, remote = f"pbrl-sshhub-{tag}", f"pbrl-sshrem-{tag}"
    vh, vr = f"sh{tag}", f"sr{tag}"
    keys = tmp_path / "ssh"
    keys.mkdir()
    for name in ("user", "host"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", f"pbrl-test-{name}",
                        "-f", str(keys / name)], check=True, capture_output=True)
    (keys / "authorized_keys").write_text((keys / "user.pub").read_text())
    port = free_port()
    config = keys / "sshd_config"
    config.write_text("\n".join([
        f"ListenAddress {REMOTE_ADDR}", f"Port {port}", f"HostKey {keys / 'host'}",
        "PasswordAuthentication no", "KbdInteractiveAuthentication no", "PubkeyAuthentication yes",
        f"AuthorizedKeysFile {keys / 'authorized_keys'}", "StrictModes no", f"PidFile {keys / 'sshd.pid'}",
        "UsePAM no", "PermitRootLogin prohibit-password", "X11Forwarding no", "PrintMotd no",
        "Subsystem sftp internal-sftp", ""]))
    privsep = Path("/run/sshd")            # sshd refuses to start without its privilege-separation dir
    made_privsep = not privsep.exists()
    privsep.mkdir(mode=0o755, exist_ok=True)
    sshd = None
    try:
        for ns in (hub, remote):
            subprocess.run(["ip", "netns", "add", ns], check=True, capture_output=True)
        ip("link", "add", vh, "type", "veth", "peer", "name", vr)
        ip("link", "set", vh, "netns", hub)
        ip("link", "set", vr, "netns", remote)
        for ns, dev, addr in ((hub, vh, HUB_ADDR), (remote, vr, REMOTE_ADDR)):
            ip("addr", "add", f"{addr}/24", "dev", dev, ns=ns)
            ip("link", "set", dev, "up", ns=ns)
            ip("link", "set", "lo", "up", ns=ns)
        sshd_log = keys / "sshd.log"
        with open(sshd_log, "wb") as out:
            sshd = subprocess.Popen(["ip", "netns", "exec", remote, SSHD, "-D", "-e", "-f", str(config)],
                                    stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True)
        options = ["-F", "/dev/null", "-p", str(port), "-i", str(keys / "user"), "-o", "IdentitiesOnly=yes",
                   "-o", "StrictHostKeyChecking=no", "-o", "UserKnownHostsFile=/dev/null",
                   "-o", "LogLevel=ERROR", "-o", "ConnectTimeout=5",
                   "-o", "ServerAliveInterval=2", "-o", "ServerAliveCountMax=3"]
        dest = f"root@{REMOTE_ADDR}"
        deadline = time.monotonic() + 15
        while True:   # listening, and our key lets us in (BatchMode: never a password prompt)
            probe = subprocess.run(["ip", "netns", "exec", hub, "ssh", "-o", "BatchMode=yes", *options, dest,
                                    "cat /proc/self/net/dev"], capture_output=True, text=True, timeout=20)
            if probe.returncode == 0:
                break
            assert sshd.poll() is None, "sshd exited:\n" + sshd_log.read_text()
            assert time.monotonic() < deadline, (f"ssh to the test's sshd failed: {probe.stderr}\n"
                                                 + sshd_log.read_text())
            time.sleep(0.2)
        assert vr in probe.stdout, "the ssh session does not run in the remote namespace"
        yield {"hub": hub, "remote": remote, "dest": dest, "options": options, "sshd": sshd.pid,
               "sshd_log": sshd_log}
    finally:
        if sshd is not None and sshd.poll() is None:
            sshd.terminate()
            sshd.wait(10)
        for ns in (hub, remote):
            for pid in ns_pids(ns):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for path in pidfiles(run_id):   # the remote side's (it shares this /tmp)
            path.unlink(missing_ok=True)
        if made_privsep:
            try:
                privsep.rmdir()
            except OSError:
                pass


def write_cluster(tmp_path: Path, run_id: str, host: dict, roles: list[dict], router_on: str = "remote",
                  secure: bool = False, **settings) -> Path:
    """A cluster file: the router on the remote host (or in the hub, where launch runs), ``roles``
    on the remote host over ssh; ``secure``: per-role certificates (sent over ssh) and the ACL."""
    scheme = "tls" if secure else "tcp"
    endpoint = f"{scheme}/{REMOTE_ADDR if router_on == 'remote' else HUB_ADDR}:{free_port()}"
    router = {"role": "router", "args": ["--listen", endpoint]}
    remote = {"ssh": host["dest"], "ssh_options": host["options"], "workdir": str(REPO),
              "python": sys.executable, "roles": ([router] if router_on == "remote" else []) + roles}
    security = {"certs": str(tmp_path / "certs")} if secure else {"insecure": True}
    cluster = {"run": run_id, "connect": endpoint, **security, "restart_backoff_s": 0.2,
               "start_timeout_s": 30, "hosts": {"hub": {"roles": [router] if router_on == "hub" else []},
                                                "remote": remote}, **settings}
    path = tmp_path / "cluster.yaml"
    path.write_text(yaml.safe_dump(cluster))
    return path


# an actor that waits for a policy (no seed steps, and there is no learner): it lives until stopped
IDLE_ACTOR = {"role": "actor", "id": "actor-0", "final": True, "args": ["--env", "Pendulum-v1"]}


def start_launch(procs, host: dict, cluster: Path, out: Path):
    return procs.command(["ip", "netns", "exec", host["hub"], sys.executable, "-m", "pbrl.cli", "launch",
                          str(cluster), "--out", str(out)], name="launch")


def remote_pid(run_id: str, name: str) -> int | None:
    """The PID the remote side wrote for the role's newest start."""
    try:
        return int(Path(f"/tmp/pbrl-{run_id}-{name}.pid").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def pidfiles(run_id: str) -> list[Path]:
    return list(Path("/tmp").glob(f"pbrl-{run_id}-*.pid"))


def of_run(pid: int, run_id: str, name: str = "") -> bool:
    """The process is a role of the run (the environment the supervisor's remote command gives it)."""
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return False
    return any(e.decode(errors="replace").startswith(f"PBRL_CHILD={run_id}/{name}") for e in env)


def run_pids(host: dict, run_id: str) -> set[int]:
    """Processes of the run in the remote namespace, and any ssh session besides the listener."""
    return {p for p in ns_pids(host["remote"]) if p != host["sshd"] and alive(p)
            and (of_run(p, run_id) or cmdline(p).startswith("sshd:"))}


def wait_until(predicate, timeout: float, what: str, launch=None, procs=None):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if launch is not None:
            assert launch.poll() is None, f"launch exited while waiting for {what}:\n{procs.output(launch)[-3000:]}"
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}" + (
            f"\nlaunch:\n{procs.output(launch)[-3000:]}" if launch is not None else "")
        time.sleep(0.1)


def said(log: Path, words: str) -> int:
    """How often the role's log has ``words`` (its output, come back through ssh)."""
    return log.read_text(errors="replace").count(words) if log.exists() else 0


def actor_joined(logs: Path) -> bool:
    return said(logs / "actor-0.log", "actor actor-0: 1 x Pendulum-v1") > 0


LISTENING = f"pbrl router listening on tcp/{REMOTE_ADDR}:"   # the remote router's first words


def connected(pid: int, port: int) -> bool:
    """The process holds an established TCP connection to ``port`` (its zenoh session is open:
    a role installs its SIGINT handler before it opens its bus)."""
    try:
        inodes = {os.readlink(f"/proc/{pid}/fd/{fd}")[8:-1] for fd in os.listdir(f"/proc/{pid}/fd")
                  if os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:[")}
        lines = Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]
    except OSError:
        return False
    for line in lines:   # sl local rem st ... inode
        fields = line.split()
        if fields[3] == "01" and int(fields[2].split(":")[1], 16) == port and fields[9] in inodes:
            return True
    return False


LABELER = {"role": "labeler", "id": "labeler-oracle", "final": True, "args": ["--teacher", "oracle"]}
LABELER_STOPPED = "labeler-oracle (oracle): sent 0"   # its last words, once SIGINT has reached it


@pytest.mark.timeout(90)
def test_roles_run_on_the_remote_host_and_their_output_comes_back(ssh_host, procs, tmp_path, run_id):
    """With the secure default: the certificates go over ssh, the router runs its ACL."""
    # actor-0: 256 random steps (the chunks its first window allows), then it exits 0: the run ends
    actor = {"role": "actor", "id": "actor-0", "final": True,
             "args": ["--env", "Pendulum-v1", "--seed-steps", "256", "--max-steps", "256"]}
    cluster = write_cluster(tmp_path, run_id, ssh_host, [actor], secure=True)
    logs = tmp_path / "out" / "logs"
    launch = start_launch(procs, ssh_host, cluster, tmp_path / "out")
    seen: dict[str, int] = {}

    def in_namespace() -> bool:
        for name in ("router", "actor-0"):
            pid = remote_pid(run_id, name)
            if pid and pid in ns_pids(ssh_host["remote"]) and of_run(pid, run_id, name):
                seen[name] = pid
        return len(seen) == 2

    wait_until(in_namespace, 30, "the router's and actor-0's processes in the remote namespace", launch, procs)
    for name, pid in seen.items():
        assert f"pbrl.cli {name.split('-')[0]}" in cmdline(pid) and pid not in ns_pids(ssh_host["hub"])
    assert procs.wait(launch, 60) == 0, procs.output(launch)[-3000:]
    out = procs.output(launch)
    assert f"run {run_id}: finished" in out and "actor-0 finished" in out, out
    for name in ("router", "actor-0"):
        log = (logs / f"{name}.log").read_text(errors="replace")
        assert log.startswith("--- ") and " start ssh -o BatchMode=yes " in log.splitlines()[0], log
        assert log.count("--- ") == 1 and "ssh: " not in log, log   # one start; ssh had nothing to say
    # the router's stdout, naming the remote address; its ACL made from the certificates sent
    assert said(logs / "router.log", LISTENING.replace("tcp/", "tls/")) == 1
    assert said(logs / "router.log", "(access control: 2 identities)") == 1   # actor-0, launch
    assert actor_joined(logs)                            # the actor's stderr (its logging)
    # the end of the run stopped the router there; nothing of the run is left on the remote host
    wait_until(lambda: not run_pids(ssh_host, run_id), 10, "the run's remote processes to go")
    assert not any(alive(p) for p in seen.values())
    assert not pidfiles(run_id)


@pytest.mark.timeout(90)
def test_ctrl_c_stops_the_remote_roles(ssh_host, procs, tmp_path, run_id):
    cluster = write_cluster(tmp_path, run_id, ssh_host, [LABELER])
    port = int(yaml.safe_load(cluster.read_text())["connect"].rsplit(":", 1)[1])
    logs = tmp_path / "out" / "logs"
    launch = start_launch(procs, ssh_host, cluster, tmp_path / "out")
    wait_until(lambda: connected(remote_pid(run_id, "labeler-oracle") or 0, port), 30,
               "the labeler to connect to the router", launch, procs)
    pids = {remote_pid(run_id, n) for n in ("router", "labeler-oracle")}
    assert all(p in ns_pids(ssh_host["remote"]) for p in pids), pids
    began = time.monotonic()
    os.kill(launch.pid, signal.SIGINT)                          # Ctrl-C at launch's terminal
    assert procs.wait(launch, 30) == 1, procs.output(launch)[-3000:]
    out = procs.output(launch)
    assert f"run {run_id}: interrupted" in out and "did not stop" not in out, out
    assert time.monotonic() - began < 15, "the remote roles took the stop timeout"
    wait_until(lambda: not run_pids(ssh_host, run_id), 10, "the run's remote processes to go")
    assert not any(alive(p) for p in pids) and not pidfiles(run_id)
    assert said(logs / "labeler-oracle.log", LABELER_STOPPED) == 1     # SIGINT reached it there
    for name in ("router", "labeler-oracle"):
        log = (logs / f"{name}.log").read_text(errors="replace")
        assert "Traceback" not in log and "ssh: " not in log, log


@pytest.mark.timeout(90)
def test_a_dropped_ssh_connection_is_reported_and_the_role_restarted(ssh_host, procs, tmp_path, run_id):
    cluster = write_cluster(tmp_path, run_id, ssh_host, [LABELER])
    logs = tmp_path / "out" / "logs"
    launch = start_launch(procs, ssh_host, cluster, tmp_path / "out")
    wait_until(lambda: said(logs / "router.log", LISTENING) and remote_pid(run_id, "labeler-oracle"),
               30, "the router to listen", launch, procs)
    first = remote_pid(run_id, "router")
    labeler_pid = remote_pid(run_id, "labeler-oracle")
    session = int(Path(f"/proc/{first}/stat").read_text().rsplit(")", 1)[1].split()[1])   # its parent
    assert cmdline(session).startswith("sshd:"), cmdline(session)
    os.kill(session, signal.SIGKILL)     # the connection drops; the router there lives on, holding its port

    lost = f"router lost its ssh connection to {ssh_host['dest']} (Connection to {REMOTE_ADDR} closed by remote host.)"
    wait_until(lambda: lost in procs.output(launch), 20, "launch to report the lost connection", launch, procs)
    assert "restart 1/3" in procs.output(launch).split(lost, 1)[1].splitlines()[0]
    # the restart stopped the orphan before the new router started: it could listen on the port again
    wait_until(lambda: said(logs / "router.log", LISTENING) == 2, 20, "the restarted router to listen",
               launch, procs)
    second = remote_pid(run_id, "router")
    assert second != first and not alive(first) and second in ns_pids(ssh_host["remote"])
    log = (logs / "router.log").read_text()
    assert log.count("--- ") == 2 and f"stopped the earlier process {first} of this role" in log, log
    assert f"ssh: Connection to {REMOTE_ADDR} closed by remote host." in log and "Traceback" not in log, log
    # the other role was not touched
    assert remote_pid(run_id, "labeler-oracle") == labeler_pid and alive(labeler_pid)
    assert said(logs / "labeler-oracle.log", "--- ") == 1

    os.kill(launch.pid, signal.SIGINT)
    assert procs.wait(launch, 30) == 1, procs.output(launch)[-3000:]
    wait_until(lambda: not run_pids(ssh_host, run_id), 10, "the run's remote processes to go")
    assert said(logs / "labeler-oracle.log", LABELER_STOPPED) == 1   # it left in order
    assert not pidfiles(run_id)


@pytest.mark.timeout(60)
def test_an_ssh_that_cannot_get_in_is_reported_with_its_words(ssh_host, procs, tmp_path, run_id):
    stranger = tmp_path / "stranger"      # a key the remote host does not authorise
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(stranger)], check=True,
                   capture_output=True)
    options = list(ssh_host["options"])
    options[options.index("-i") + 1] = str(stranger)
    cluster = write_cluster(tmp_path, run_id, {**ssh_host, "options": options}, [IDLE_ACTOR], router_on="hub",
                            max_restarts=1)
    launch = start_launch(procs, ssh_host, cluster, tmp_path / "out")
    assert procs.wait(launch, 40) == 1, procs.output(launch)[-3000:]
    out = procs.output(launch)
    refused = f"could not reach remote over ssh ({ssh_host['dest']}: Permission denied (publickey).)"
    assert f"actor-0 {refused}; restart 1/1" in out, out
    assert f"run {run_id}: actor-0 {refused} after 1 restarts" in out, out
    log = (tmp_path / "out" / "logs" / "actor-0.log").read_text()
    assert log.count("--- ") == 2 and log.count(f"ssh: {ssh_host['dest']}: Permission denied") == 2, log
    assert "cannot make sure" not in out          # it never ran there: nothing to look for
    assert not pidfiles(run_id)
