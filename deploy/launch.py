"""pbrl launch: start the roles a cluster file lists on their hosts, watch them, tear them down.

    pbrl launch deploy/cluster-3hosts.yaml [--run RUN] [--out DIR]

A cluster file (see deploy/cluster-1host.yaml and deploy/cluster-3hosts.yaml):

    run: ""                          # run id; "" = launch-<date>-<time>
    connect: tcp/10.0.0.1:7447       # the router every role connects to
    monitor_connect: ""              # where this command reaches the router ("" = connect)
    config: deploy/run.yaml          # role settings (--config) as seen from each host's workdir
    hosts:
      head:
        ssh: user@10.0.0.1           # or exec: [ip, netns, exec, NS]; neither = this host
        workdir: pbrl                # remote: the checkout to run in
        python: .venv/bin/python     # remote: the interpreter that has pbrl installed
        roles:
          - {role: router, args: [--listen, tcp/0.0.0.0:7447]}
          - {role: recorder}         # writes runs/<run>/log.mcap on its host
          - {role: reward-service}
          - {role: learner, args: [--total-env-steps, "100000"]}
      ...

Every role but the router gets ``--run RUN --connect ENDPOINT --id ID`` (and ``--config``); ``{run}``
in an argument becomes the run id. A role that dies is restarted with backoff; the learner's
exit (status 0) ends the run; Ctrl-C stops every role in order, the recorder after the others.
Each role's output goes to <out>/logs/<id>.log and the metrics to <out>/tensorboard/.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from deploy.roles import ROLES
from deploy.status import run_supervised
from deploy.supervisor import Child, Supervision, Supervisor
from pbrl.bus import Bus
from pbrl.config import BusConfig, ConfigError, from_dict, load_yaml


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
    connect: str = "tcp/127.0.0.1:7447"
    monitor_connect: str = ""
    config: str = ""
    hosts: dict = field(default_factory=dict)   # host name -> HostEntry keys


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
        prefix = (["ssh", "-o", "BatchMode=yes", *map(str, host.ssh_options), host.ssh] if host.ssh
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
    if not any(k.final for k in kids):
        raise ConfigError(f"{where}: no role ends the run: add a learner (or mark a role final: true)")
    kids.sort(key=lambda k: ROLES[k.role].start_order)
    return kids


def _child(cluster: ClusterConfig, host_name: str, host: HostEntry, prefix: list[str], entry: RoleEntry) -> Child:
    name = entry.id or entry.role
    args = [str(a).replace("{run}", cluster.run) for a in entry.args]
    role = ROLES[entry.role]
    command = role.command
    if entry.role == "router":
        argv = [command, *args]
    else:
        argv = [command, "--run", cluster.run, "--connect", cluster.connect]
        if entry.role == "recorder":
            if "--out" not in args:
                argv += ["--out", f"runs/{cluster.run}/log.mcap"]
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


def _open_bus(cluster: ClusterConfig) -> Bus:
    endpoint = cluster.monitor_connect or cluster.connect
    deadline = time.monotonic() + cluster.start_timeout_s
    while True:
        try:
            return Bus(BusConfig(connect=[endpoint]), cluster.run, "supervisor", "launch")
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
    outcome, summary = supervise_cluster(cluster, kids, out, lambda: _open_bus(cluster))
    print(f"\nrun {cluster.run}: {outcome}")
    for key in ("env_steps", "labels", "heldout_accuracy", "eval_return"):
        if key in summary:
            print(f"  {key}: {summary[key]:,.3f}")
    print(f"  roles' output: {out / 'logs'}; curves: tensorboard --logdir {out / 'tensorboard'}")
    return 0 if outcome == "finished" else 1


if __name__ == "__main__":
    sys.exit(main())
