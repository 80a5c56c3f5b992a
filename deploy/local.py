"""pbrl local: a whole preference-learning run on this host, each role its own process.

    pbrl local                                       # Pendulum-v1, PEBBLE (SAC), an oracle
                                                     # teacher, 100 labels, 10k env steps
    pbrl local --method qpa --env HalfCheetah-v5 --steps 100000 --budget 1000
    pbrl local --teacher oracle --teacher mistake --actors 2 --seed 3
    pbrl local --reward env                          # the same run on the true reward (baseline)
    pbrl local --reward untrained                    # the zero-label control
    pbrl local --config run.yaml --set learner.sac.lr=1e-3 --set reward_service.acquisition=bald

Starts a router on a unix socket in the run folder (runs/<run>/bus, the folder mode 0700: no other
user of the host can join the run; ``local.port`` N listens on loopback TCP instead, open to every
local user; ``local.secure`` runs it as ``pbrl launch`` does, over loopback TLS with a certificate
per role and the router's access control), the recorder, the reward service, the learner, the
labelers and the actors; shows their status until the learner has taken its steps, then stops
everything in order (the recorder last, so the log is finished and indexed). A role that dies is
restarted (``local.max_restarts`` times, with backoff); Ctrl-C stops the run cleanly.

``--method`` picks a preset of deploy/methods.py (the role keys each paper's method sets) under
the config file. The config file holds a ``local:`` section (LocalConfig keys) and the roles' sections (``actor:``,
``learner:``, ``reward_service:``, ``labeler:``); --set SECTION.KEY=VALUE overrides one key and
flags override both. The run folder runs/<run>/ gets the resolved config (config.yaml, also in
the log's metadata), log.mcap (and log.1.mcap, ... after a recorder restart: one log),
tensorboard/, policy_final.pb, the reward service's state, each labeler's accepted acks in
labels/<id>.acks.jsonl and each process's output in logs/.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import yaml

from deploy.launch import ClusterConfig, children, issue_certs, supervise_cluster
from deploy.methods import METHODS, algo_of, methods_training
from deploy.roles import config_sections
from deploy.run_rules import (actor_seed, config_file, learns_reward, log_file, policy_file,
                              reward_service_state_dir, runs_evaluator)
from deploy.supervisor import Supervision
from labeler.config import TEACHERS, page_notice
from learner.config import REWARDS
from pbrl import envs
from pbrl.algorithms import POLICY_LEARNERS, discrete_learners
from pbrl.bus.session import Bus
from pbrl.config import ENV_SPEC, BusConfig, ConfigError, from_dict, load_yaml, merge, parse_overrides
from pbrl.bus.ports import free_port, wait_for_port, wait_for_socket

# a unix socket's path must fit sockaddr_un (108 bytes with its terminating NUL)
MAX_SOCKET_PATH = 107


@dataclass
class LocalConfig(Supervision):
    run: str = ""                   # run id; "" = local-<date>-<time>
    runs_dir: str = "runs"
    env: str = field(default="Pendulum-v1", metadata=ENV_SPEC)   # an env spec (pbrl.envs)
    method: str = "pebble"          # a preset of deploy/methods.py: pebble, rune, qpa, prefppo, sac, ...
    algo: str = ""                  # a learner of pbrl.algorithms (sac, ppo); "": the method's
    reward: str = ""                # model: learn the reward from preferences; env: true reward;
                                    # untrained: the zero-label control; "": the method's
    steps: int = 10_000             # env steps the learner trains on
    budget: int = 100               # labels in all
    rounds: int = 10                # the budget comes in this many rounds, one every steps/rounds env steps
    teachers: list = field(default_factory=lambda: ["oracle"])
    actors: int = 1
    envs_per_actor: int = 1
    seed: int = 0
    port: int = 0                   # 0: a unix socket in the run folder (private to this user);
                                    # N: loopback TCP port N, which any local user can join
    secure: bool = False            # as pbrl launch: loopback TLS, a certificate per role in
                                    # runs/<run>/certs and the router's access control

    def __post_init__(self):
        self.env = envs.key(self.env)
        if not envs.registered(self.env):
            raise ConfigError(f"local.env {self.env!r} is not an env pbrl can build: a registered "
                              "gymnasium id, dmc:DOMAIN-TASK (e.g. dmc:walker-walk), "
                              "metaworld:TASK-v3 (e.g. metaworld:button-press-v3); pbrl/envs/__init__.py "
                              "lists what else")
        if self.method not in METHODS:
            raise ConfigError(f"local.method {self.method!r} is not one of {', '.join(METHODS)}")
        preset = METHODS[self.method](self.steps, 0)["learner"]
        self.algo = self.algo or preset["algo"]
        self.reward = self.reward or preset["reward"]
        if self.algo not in POLICY_LEARNERS:
            raise ConfigError(f"local.algo {self.algo!r} must be {' or '.join(POLICY_LEARNERS)}")
        if self.reward not in REWARDS:
            raise ConfigError(f"local.reward {self.reward!r} must be {', '.join(REWARDS)}")
        for name in ("steps", "actors", "envs_per_actor", "rounds"):
            if getattr(self, name) < 1:
                raise ConfigError(f"local.{name} must be at least 1, not {getattr(self, name)}")
        if self.budget < 0:
            raise ConfigError(f"local.budget must be >= 0, not {self.budget}")
        if isinstance(self.teachers, str):
            self.teachers = [self.teachers]
        unknown = [t for t in self.teachers if t not in TEACHERS]
        if unknown:
            raise ConfigError(f"local.teachers: {', '.join(unknown)} not one of {', '.join(TEACHERS)}")
        if self.reward == "model" and not self.teachers:
            raise ConfigError("local.teachers is empty: a run on the learned reward needs a teacher "
                              "(--teacher oracle), or use --reward env")


def profile(cfg: LocalConfig, run_dir: Path) -> dict:
    """The role sections a local run starts from (the method's preset over the run's sizes),
    before the config file and --set."""
    learning_starts = min(5000, max(1000, cfg.steps // 10))
    per_round = math.ceil(cfg.budget / cfg.rounds) if cfg.budget else 0
    preset = METHODS[cfg.method](cfg.steps, learning_starts)
    # the rounds fit between the first (after any pre-training) and the end of the run
    first_round = preset.get("reward_service", {}).get("first_round_steps", 0)
    round_every = max(1, (cfg.steps - first_round) // cfg.rounds)
    return merge({
        "learner": {"algo": cfg.algo, "env": cfg.env, "seed": cfg.seed, "reward": cfg.reward,
                    "total_env_steps": cfg.steps, "eval_every_steps": max(1000, cfg.steps // 5),
                    "eval_episodes": 3, "save_weights": str(policy_file(run_dir)),
                    "sac": {"learning_starts": learning_starts}},
        # pad: an episode that ends early (Hopper falling) still makes a segment, its last step
        # repeated, so the teacher can prefer staying up
        "reward_service": {"env": cfg.env, "seed": cfg.seed, "budget_total": cfg.budget,
                           "budget_per_round": per_round,
                           "short_tail": "pad",
                           "round_every_steps": round_every, "schedule_steps": cfg.steps},
        "actor": {"env": cfg.env, "num_envs": cfg.envs_per_actor,
                  "seed_steps": learning_starts // cfg.actors if POLICY_LEARNERS[cfg.algo].seed_steps else 0},
        "labeler": {"seed": cfg.seed},
    }, {name: {k: v for k, v in section.items() if k not in ("algo", "reward")}
        for name, section in preset.items()})


def resolve(file_values: dict, overrides: dict, flags: dict) -> tuple[LocalConfig, dict]:
    """LocalConfig and the full, validated role sections: profile, then file, then --set, then flags."""
    local_values = merge(file_values.get("local") or {}, overrides.get("local") or {})
    local_values.update({k: v for k, v in flags.items() if v is not None})
    local = from_dict(LocalConfig, local_values, "local")
    if not local.run:
        local.run = time.strftime("local-%Y%m%d-%H%M%S")
    run_dir = Path(local.runs_dir) / local.run
    base = profile(local, run_dir)
    role_sections = config_sections()
    unknown = set(file_values) - set(role_sections) - {"local"} - {"mode", "connect", "listen"}
    unknown |= set(overrides) - set(role_sections) - {"local"}
    if unknown:
        raise ConfigError(f"unknown config section(s) {', '.join(sorted(unknown))}: the sections are "
                          f"local, {', '.join(role_sections)}")
    sections = {}
    for name, cls in role_sections.items():
        values = merge(merge(base.get(name, {}), file_values.get(name) or {}), overrides.get(name) or {})
        sections[name] = asdict(from_dict(cls, values, name))
    learner = sections["learner"]
    if learns_reward(sections) and not local.budget:
        raise ConfigError("a run on the learned reward needs labels: set --budget above 0, or --reward env")
    if not POLICY_LEARNERS[learner["algo"]].discrete_actions and _discrete_actions(learner["env"]):
        takers = discrete_learners()
        methods = ", ".join(f"{m} ({algo_of(m).upper()})" for m in methods_training(takers))
        raise ConfigError(f"{learner['algo'].upper()} needs continuous actions; {learner['env']} has discrete "
                          f"ones: use --method {methods}, or --algo {' or '.join(takers)}")
    for section in ("actor", "reward_service"):
        if sections[section]["env"] not in (learner["env"], ""):
            raise ConfigError(f"learner.env {learner['env']!r} and {section}.env "
                              f"{sections[section]['env']!r} differ")
    return local, sections


def _discrete_actions(env_key: str) -> bool:
    import gymnasium as gym

    env = envs.make(env_key)
    try:
        return isinstance(env.action_space, gym.spaces.Discrete)
    finally:
        env.close()


def cluster(local: LocalConfig, sections: dict, run_dir: Path, endpoint: str,
            role_args: dict[str, list[str]], certs: str = "") -> ClusterConfig:
    """The run as a one-host cluster description; ``role_args`` adds arguments to a role's
    command; ``certs``: the run's certificates folder (local.secure)."""
    learned = learns_reward(sections)
    roles = [{"role": "router", "args": ["--listen", endpoint]},
             {"role": "recorder", "args": ["--out", str(log_file(run_dir))]}]
    if learned:
        roles.append({"role": "reward-service",
                      "args": ["--state-dir", str(reward_service_state_dir(run_dir))]})
    roles.append({"role": "learner"})
    if runs_evaluator(sections):
        roles.append({"role": "evaluator"})
    if learned:
        seen: dict[str, int] = {}
        for teacher in local.teachers:
            seen[teacher] = seen.get(teacher, 0) + 1
            name = f"labeler-{teacher}" + (f"-{seen[teacher]}" if seen[teacher] > 1 else "")
            roles.append({"role": "labeler", "id": name, "args": [
                "--teacher", teacher, "--acks-file", str(run_dir / "labels" / f"{name}.acks.jsonl")]})
    for i in range(local.actors):
        seed = actor_seed(sections["actor"]["seed"], local.seed, i)
        roles.append({"role": "actor", "id": f"actor-{i}", "args": ["--seed", str(seed)]})
    for entry in roles:
        entry["args"] = [*entry.get("args", []), *role_args.get(entry["role"], [])]
    supervision = {f.name: getattr(local, f.name) for f in fields(Supervision)}
    # private by the run folder's mode (a unix socket), or by certificates (local.secure)
    return ClusterConfig(run=local.run, connect=endpoint, config=str(config_file(run_dir)),
                         hosts={"local": {"roles": roles}}, insecure=not certs,
                         certs=certs or ClusterConfig.certs, **supervision)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbrl local", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="YAML file: a local: section and role sections")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one key, e.g. learner.sac.lr=1e-3 or local.budget=300; repeatable")
    p.add_argument("--run", help="run id (default local-<date>-<time>)")
    p.add_argument("--runs-dir", help="where run folders go (default runs)")
    p.add_argument("--env", help="env: a gymnasium id, dmc:DOMAIN-TASK, metaworld:TASK-v3 "
                                 "(default Pendulum-v1; pbrl/envs/__init__.py says what else)")
    p.add_argument("--env-kwargs", metavar="JSON", help="keyword arguments of the env, e.g. "
                   "'{\"forward_reward_weight\": 2.0}'")
    p.add_argument("--env-wrapper", action="append", default=[], metavar="NAME|JSON",
                   help="a gymnasium wrapper, e.g. FlattenObservation or '{\"TimeLimit\": "
                        "{\"max_episode_steps\": 200}}'; repeatable")
    p.add_argument("--method", choices=sorted(METHODS),
                   help="method preset (default pebble; deploy/methods.py says what each sets)")
    p.add_argument("--algo", choices=tuple(POLICY_LEARNERS), help="default: the method's")
    p.add_argument("--reward", choices=REWARDS,
                   help="model: learned from preferences; env: the env's reward; untrained: the "
                        "zero-label control (default: the method's)")
    p.add_argument("--steps", type=int, help="env steps to train on (default 10000)")
    p.add_argument("--budget", type=int, help="labels in all (default 100)")
    p.add_argument("--teacher", action="append", choices=TEACHERS,
                   help="a labeler with this teacher, repeatable (default one oracle)")
    p.add_argument("--actors", type=int, help="actor processes (default 1)")
    p.add_argument("--seed", type=int)
    return p


def env_from_flags(args: argparse.Namespace, file_values: dict) -> str | None:
    """--env, --env-kwargs and --env-wrapper as an env spec (None: the file's or the default)."""
    if args.env is None and args.env_kwargs is None and not args.env_wrapper:
        return None
    env_id, kwargs, wrappers = envs.parse(args.env or (file_values.get("local") or {}).get("env")
                                          or LocalConfig.env)
    if args.env_kwargs is not None:
        try:
            kwargs = json.loads(args.env_kwargs)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"--env-kwargs is not valid JSON ({exc}): write e.g. "
                              "'{\"forward_reward_weight\": 2.0}'") from None
    for item in args.env_wrapper:
        try:
            wrappers.append(json.loads(item) if item.lstrip().startswith("{") else item)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"--env-wrapper {item!r} is not valid JSON ({exc})") from None
    return envs.key({"id": env_id, "kwargs": kwargs, "wrappers": wrappers})


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    file_values = load_yaml(args.config) if args.config else {}
    overrides = parse_overrides(args.set)
    local, sections = resolve(file_values, overrides, {
        "run": args.run, "runs_dir": args.runs_dir, "env": env_from_flags(args, file_values),
        "method": args.method,
        "algo": args.algo,
        "reward": args.reward, "steps": args.steps, "budget": args.budget, "teachers": args.teacher,
        "actors": args.actors, "seed": args.seed})
    return run_local(local, sections)


def run_local(local: LocalConfig, sections: dict, role_args: dict[str, list[str]] | None = None) -> int:
    """Start, supervise and stop a resolved local run; ``role_args``: role -> extra arguments of
    its command (``pbrl resume`` links the recorder and the reward service to the old log)."""
    run_dir = Path(local.runs_dir) / local.run
    if log_file(run_dir).exists():
        raise ConfigError(f"run folder {run_dir} already holds a log: choose another --run "
                          f"(or continue it with pbrl resume {log_file(run_dir)})")
    (run_dir / "labels").mkdir(parents=True, exist_ok=True)
    os.chmod(run_dir, 0o700)     # the socket, the config, the logs and the labels are this user's
    certs = str(run_dir / "certs") if local.secure else ""
    if local.secure:
        port = local.port or free_port()
        endpoint = f"tls/127.0.0.1:{port}"
        wait = lambda: wait_for_port(port, local.start_timeout_s)  # noqa: E731
    elif local.port:
        endpoint = f"tcp/127.0.0.1:{local.port}"
        print(f"pbrl local: listening on {endpoint}: any user of this host can join the run "
              "(leave local.port at 0 for a private unix socket)", flush=True)
        wait = lambda: wait_for_port(local.port, local.start_timeout_s)  # noqa: E731
    else:
        socket_path = (run_dir / "bus").resolve()
        if len(str(socket_path).encode()) > MAX_SOCKET_PATH:
            raise ConfigError(f"the run's socket {socket_path} is longer than {MAX_SOCKET_PATH} "
                              "bytes, the most a unix socket's path may be: use a shorter --runs-dir "
                              "or --run (or local.port for loopback TCP)")
        socket_path.unlink(missing_ok=True)      # a socket left by a run that was killed
        endpoint = f"unixsock-stream/{socket_path}"
        wait = lambda: wait_for_socket(socket_path, local.start_timeout_s)  # noqa: E731
    resolved = {"mode": "client", "connect": [endpoint], **({"certs": certs} if certs else {}),
                "local": asdict(local), **sections}
    config_file(run_dir).write_text(yaml.safe_dump(resolved, sort_keys=False))

    description = cluster(local, sections, run_dir, endpoint, role_args or {}, certs)
    kids = children(description, str(config_file(run_dir)))
    if local.secure:
        issue_certs(description, kids, supervisor_id="local")
    learner = sections["learner"]
    print(f"pbrl local: run {local.run} in {run_dir}: {learner['algo']} on {learner['env']}, "
          f"{learner['total_env_steps']:,} env steps, "
          + (f"{local.budget} labels ({', '.join(local.teachers)})"
             if learns_reward(sections) else "true reward"), flush=True)
    for entry in description.hosts["local"]["roles"]:
        if entry["role"] == "labeler" and entry["args"][entry["args"].index("--teacher") + 1] == "human":
            print(page_notice(sections["labeler"], entry["id"], run_dir / "logs" / f"{entry['id']}.log"),
                  flush=True)

    def open_bus() -> Bus:
        try:
            wait()
        except TimeoutError:
            raise RuntimeError(f"the router did not listen on {endpoint}: see {run_dir / 'logs' / 'router.log'}") from None
        return Bus(BusConfig(connect=[endpoint], certs=certs), local.run, "supervisor", "local")

    outcome, summary = supervise_cluster(description, kids, run_dir, open_bus, learner["total_env_steps"])
    report(local, run_dir, outcome, summary, learner)
    return 0 if outcome == "finished" else 1


REFERENCES = Path(__file__).with_name("references.yaml")


def references(env: str, steps: int, reward: str, final: float, random: float | None) -> list[str]:
    """What the run's final return compares with: a random policy on the same evaluation episodes
    (the evaluator measures it), and the zero-label and true-reward runs measured for this env and
    size (deploy/references.yaml, from BENCHMARKS.md)."""
    lines = [f"random policy {random:,.1f}"] if random is not None else []
    measured = (yaml.safe_load(REFERENCES.read_text()) or {}).get(env, {}).get(steps)
    if measured:
        zero, true = measured["zero_label"], measured["true_reward"]
        lines.append(f"zero-label control {zero:,.1f}, SAC on the true reward {true:,.1f} ({measured['source']})")
        if reward == "model" and true != zero:
            lines.append(f"this run got {(final - zero) / (true - zero):.2f} of the way from the "
                         "zero-label control to the true reward")
    return lines


def report(local: LocalConfig, run_dir: Path, outcome: str, summary: dict, learner: dict) -> None:
    from pbrl.log.reader import LogError, LogReader

    print(f"\nrun {local.run}: {outcome}")
    for key, label in (("env_steps", "env steps"), ("updates", "updates"), ("labels", "labels"),
                       ("heldout_accuracy", "reward-model held-out accuracy"),
                       ("env_reward_agreement", "r̂ agreement with the env reward"),
                       ("eval_return", "final eval return (true reward)"),
                       ("eval_success", "final eval success rate")):
        if key in summary and math.isfinite(summary[key]):
            print(f"  {label}: {summary[key]:,.3f}".rstrip("0").rstrip("."))
    if outcome == "finished" and math.isfinite(summary.get("eval_return", math.nan)):
        lines = references(learner["env"], local.steps, learner["reward"], summary["eval_return"],
                           summary.get("eval_random_return"))
        if lines:
            print(f"  for reference, {learner['env']} at {local.steps:,} env steps: " + "; ".join(lines))
    log_path = log_file(run_dir)
    try:
        with LogReader(log_path) as log:
            s = log.summary()
        counts = {}
        for t in s.topics:
            kind = t.topic.split("/")[2] if t.topic.count("/") >= 2 else t.topic
            counts[kind] = counts.get(kind, 0) + t.count
        print(f"  log: {log_path} ({s.size_bytes / 1e6:.1f} MB, {s.message_count:,} messages: "
              + ", ".join(f"{k} {v:,}" for k, v in sorted(counts.items())) + ")")
    except LogError as exc:
        print(f"  log: {exc}")
    print(f"  run folder: {run_dir}  (config.yaml, log.mcap, tensorboard/, policy_final.pb, logs/)")
    if shutil.which("tensorboard") is None:
        print(f"  curves: pip install tensorboard && tensorboard --logdir {run_dir / 'tensorboard'}")
    else:
        print(f"  curves: tensorboard --logdir {run_dir / 'tensorboard'}")


if __name__ == "__main__":
    sys.exit(main())
