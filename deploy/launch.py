"""pbrl launch: start the roles a cluster file lists on their hosts, watch them, tear them down.

    pbrl launch deploy/cluster-3hosts.yaml [--run RUN] [--out DIR]

A cluster file (see deploy/cluster-1host.yaml and deploy/cluster-3hosts.yaml):

    run: ""                          # run id; "" = launch-<date>-<time>
    connect: tls/10.0.0.1:7447       # the router every role connects to
    certs: runs/{run}/certs          # the run's certificates, on each host under its workdir
    insecure: false                  # true: plain tcp/, no certificates, no access control
    monitor_connect: ""              # where this command reaches the router ("" = connect)
    config: deploy/run.yaml          # role settings (--config) as seen from each host's workdir
    hosts:
      head:
        ssh: user@10.0.0.1           # or exec: [ip, netns, exec, NS]; neither = this host
        workdir: pbrl                # remote: the checkout to run in
        python: .venv/bin/python     # remote: the interpreter that has pbrl installed
        roles:
          - {role: router, args: [--listen, tls/0.0.0.0:7447]}
          - {role: recorder}         # writes runs/<run>/log.mcap on its host
          - {role: reward-service}
          - {role: learner, args: [--total-env-steps, "100000"]}
      ...

Every role but the router gets ``--run RUN --connect ENDPOINT --id ID`` (and ``--config``); ``{run}``
in an argument becomes the run id. A role that dies is restarted with backoff; the learner's
exit (status 0) ends the run; Ctrl-C stops every role in order, the recorder after the others.
Each role's output goes to <out>/logs/<id>.log and the metrics to <out>/tensorboard/.

Unless the file says ``insecure: true``, the run is private to its members (deploy/SECURITY.md):
this command makes a run CA and one certificate per role and id in ``certs`` (pbrl.security.certs), sends
each host the CA certificate and its own roles' keys (never the CA key) over the host's prefix
(ssh), starts the router with ``--acl`` (the access control of pbrl.security.acl) and every role with
``--certs``, so each joins over mutual TLS as ROLE/ID and may do only what its role may.
"""

from __future__ import annotations

import argparse
import io
import shlex
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from deploy.roles import ROLES
from deploy.run_rules import log_file
from deploy.status import run_supervised
from deploy.supervisor import Child, Supervision, Supervisor, on_host
from pbrl.security import certs as C
from pbrl.bus.session import Bus
from pbrl.config import BusConfig, ConfigError, from_dict, load_yaml


# never a password prompt; a link silent for 15 s is dead (ssh exits 255 and the role is restarted)
SSH = ["ssh", "-o", "BatchMode=yes", "-o", "ServerAliveInterval=5", "-o", "ServerAliveCountMax=3"]


@dataclass
class RoleEntry:
    role: str = ""
    id: str = ""
    args: list = field(default_factory=list)
    restart: bool = True
    final: bool | None = None        # None: as its role says (the learner ends the run)
    env: dict = field(default_factory=dict)


@dataclass
class HostEntry:
    ssh: str = ""                               # ssh destination: user@host
    ssh_options: list = field(default_factory=list)   # e.g. [-p, "2222", -i, ~/.ssh/pbrl]
    exec: list = field(default_factory=list)    # any other prefix that runs a command there
    workdir: str = ""
    python: str = ""
    roles: list = field(default_factory=list)


@dataclass
class ClusterConfig(Supervision):
    run: str = ""
    connect: str = "tls/127.0.0.1:7447"
    monitor_connect: str = ""
    config: str = ""
    hosts: dict = field(default_factory=dict)   # host name -> HostEntry keys
    certs: str = "runs/{run}/certs"   # the run's certificates, on every host (relative: to its workdir)
    insecure: bool = False            # plain TCP: no certificates, no access control

    def certs_dir(self) -> str:
        return self.certs.replace("{run}", self.run)


def load_cluster(path: str, run: str | None = None) -> tuple[ClusterConfig, list[Child]]:
    values = load_yaml(path)
    cluster = from_dict(ClusterConfig, values, Path(path).name)
    if run:
        cluster.run = run
    if not cluster.run:
        cluster.run = time.strftime("launch-%Y%m%d-%H%M%S")
    return cluster, children(cluster, path)


def children(cluster: ClusterConfig, where: str) -> list[Child]:
    """The processes of a cluster description, in start order; ``where`` names it in errors."""
    if not cluster.hosts:
        raise ConfigError(f"{where}: no hosts: list each host's roles under hosts:")
    kids: list[Child] = []
    for host_name, host_values in cluster.hosts.items():
        host = from_dict(HostEntry, host_values or {}, f"hosts.{host_name}")
        if host.ssh and host.exec:
            raise ConfigError(f"hosts.{host_name}: give ssh or exec, not both")
        prefix = ([*SSH, *map(str, host.ssh_options), host.ssh] if host.ssh
                  else [str(a) for a in host.exec])
        for i, role_values in enumerate(host.roles):
            if isinstance(role_values, str):     # "- actor" is {role: actor}
                role_values = {"role": role_values}
            entry_where = f"hosts.{host_name}.roles[{i}]"
            entry = from_dict(RoleEntry, role_values, entry_where)
            if entry.role not in ROLES:
                raise ConfigError(f"{entry_where}: role {entry.role!r} is not one of {', '.join(ROLES)}")
            kids.append(_child(cluster, host_name, host, prefix, entry))
    names = [k.name for k in kids]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ConfigError(f"{where}: role ids {', '.join(duplicates)} appear twice: give each an id:")
    if not cluster.insecure:
        for endpoint in filter(None, (cluster.connect, cluster.monitor_connect)):
            if not endpoint.startswith("tls/"):
                raise ConfigError(f"{where}: {endpoint} is not a TLS endpoint: connect over "
                                  "tls/HOST:PORT (and give the router --listen tls/...), or say "
                                  "insecure: true to run without certificates and access control")
    if not any(k.final for k in kids):
        raise ConfigError(f"{where}: no role ends the run: add a learner (or mark a role final: true)")
    kids.sort(key=lambda k: ROLES[k.role].start_order)
    return kids


def _child(cluster: ClusterConfig, host_name: str, host: HostEntry, prefix: list[str], entry: RoleEntry) -> Child:
    name = entry.id or entry.role
    args = [str(a).replace("{run}", cluster.run) for a in entry.args]
    role = ROLES[entry.role]
    command = role.command
    secure = [] if cluster.insecure else ["--certs", cluster.certs_dir()]
    if entry.role == "router":
        argv = [command, *args]
        if not cluster.insecure:
            argv += ["--acl", cluster.certs_dir(), "--run", cluster.run, "--id", name]
    else:
        argv = [command, "--run", cluster.run, "--connect", cluster.connect, *secure]
        if entry.role == "recorder":
            if "--out" not in args:
                argv += ["--out", str(log_file(Path("runs") / cluster.run))]
            if cluster.config:
                argv += ["--run-config", cluster.config]
        else:
            argv += ["--id", name]
            if cluster.config:
                argv += ["--config", cluster.config]
        argv += args
    return Child(name, entry.role, argv, host=host_name, prefix=prefix, workdir=host.workdir,
                 python=host.python, restart=entry.restart,
                 final=role.final if entry.final is None else entry.final,
                 env={str(k): str(v) for k, v in entry.env.items()})


def supervise_cluster(cluster: ClusterConfig, kids: list[Child], out: Path, open_bus,
                      total_steps: int = 0) -> tuple[str, dict[str, float]]:
    """Run a cluster's processes under a Supervisor until the run ends (see run_supervised); the
    roles' output goes to ``out``/logs, the metrics to ``out``/tensorboard."""
    sup = Supervisor(kids, cluster.run, out / "logs", max_restarts=cluster.max_restarts,
                     backoff_s=cluster.restart_backoff_s, liveliness_timeout_s=cluster.liveliness_timeout_s,
                     restart_reset_s=cluster.restart_reset_s)
    return run_supervised(sup, open_bus, out / "tensorboard", cluster.start_timeout_s, total_steps)


SUPERVISOR_ID = "launch"


def _host_of(endpoint: str) -> str:
    """tls/10.0.0.1:7447 -> 10.0.0.1; tls/[::1]:7447 -> ::1"""
    address = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
    return address.strip("[]")


def issue_certs(cluster: ClusterConfig, kids: list[Child], supervisor_id: str = SUPERVISOR_ID) -> Path:
    """The run's CA and a certificate for every child and this command's supervisor, in the
    cluster's certs folder as seen from here; the router's names the hosts it is dialled by."""
    here = Path(cluster.certs_dir())
    C.init(here)
    router_names = sorted({_host_of(e) for e in (cluster.connect, cluster.monitor_connect) if e})
    for kid in kids:
        C.issue(here, kid.role, kid.name, router_names if kid.role == "router" else _page_names(kid))
    C.issue(here, "supervisor", supervisor_id)
    return here


def _page_names(kid: Child) -> list[str]:
    """The names a labeler's page is opened by off loopback (its certificate serves it over
    HTTPS): the --host it binds, or for a wildcard bind the address its host is reached by."""
    if kid.role != "labeler" or "--host" not in kid.argv:
        return []
    host = kid.argv[kid.argv.index("--host") + 1]
    if host in ("0.0.0.0", "::", ""):
        if kid.over_ssh:
            return [kid.prefix[-1].rpartition("@")[2]]
        return []
    return [] if host in ("127.0.0.1", "localhost", "::1") else [host]


def ship_certs(cluster: ClusterConfig, kids: list[Child], here: Path) -> None:
    """Send each host what its roles need of the certs folder: the CA certificate, their own
    certificates and keys, and (the router's host) every certificate, whose names the access
    control is made from. The CA key stays here. A host without a prefix or workdir shares it."""
    hosts: dict[str, list[Child]] = {}
    for kid in kids:
        hosts.setdefault(kid.host, []).append(kid)
    for host, members in hosts.items():
        first = members[0]
        if not first.prefix and not first.workdir:
            continue
        files = {"ca.pem": here / "ca.pem"}
        for kid in members:
            for path in C.cert_paths(here, kid.role, kid.name):
                files[str(path.relative_to(here))] = path
            if kid.role == "router":
                for path in here.glob("*/*.pem"):
                    if not path.name.endswith("-key.pem"):
                        files[str(path.relative_to(here))] = path
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            for name, path in sorted(files.items()):
                tar.add(path, arcname=name)
        target = cluster.certs_dir()
        script = (f"{'cd ' + shlex.quote(first.workdir) + ' && ' if first.workdir else ''}umask 077 && "
                  f"mkdir -p {shlex.quote(target)} && tar -xf - -C {shlex.quote(target)}")
        done = subprocess.run(on_host(first.prefix, script) if first.prefix else ["sh", "-c", script],
                              input=buf.getvalue(), capture_output=True, timeout=60)
        if done.returncode != 0:
            raise RuntimeError(f"cannot send the certificates to host {host}: "
                               f"{done.stderr.decode(errors='replace').strip()[-500:]}")


def _open_bus(cluster: ClusterConfig) -> Bus:
    endpoint = cluster.monitor_connect or cluster.connect
    cfg = BusConfig(connect=[endpoint], certs="" if cluster.insecure else cluster.certs_dir())
    deadline = time.monotonic() + cluster.start_timeout_s
    while True:
        try:
            return Bus(cfg, cluster.run, "supervisor", SUPERVISOR_ID)
        except Exception as exc:  # zenoh raises ZError while the router is not up yet
            if time.monotonic() > deadline:
                raise RuntimeError(f"cannot reach the router at {endpoint}: {exc}") from None
            time.sleep(0.5)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl launch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("cluster", help="cluster YAML file")
    p.add_argument("--run", help="run id (overrides the file's run:)")
    p.add_argument("--out", help="where this command keeps the roles' output and TensorBoard "
                                 "scalars (default runs/<run>)")
    args = p.parse_args(argv)
    cluster, kids = load_cluster(args.cluster, args.run)
    out = Path(args.out) if args.out else Path("runs") / cluster.run
    print(f"pbrl launch: run {cluster.run}: " + ", ".join(f"{k.name}@{k.host}" for k in kids), flush=True)
    if cluster.insecure:
        print("pbrl launch: insecure: true: no certificates, no access control", flush=True)
    else:
        ship_certs(cluster, kids, issue_certs(cluster, kids))
    outcome, summary = supervise_cluster(cluster, kids, out, lambda: _open_bus(cluster))
    print(f"\nrun {cluster.run}: {outcome}")
    for key in ("env_steps", "labels", "heldout_accuracy", "eval_return"):
        if key in summary:
            print(f"  {key}: {summary[key]:,.3f}")
    print(f"  roles' output: {out / 'logs'}; curves: tensorboard --logdir {out / 'tensorboard'}")
    return 0 if outcome == "finished" else 1


if __name__ == "__main__":
    sys.exit(main())
