"""Import a local Minari data set as a pbrl log: ``pbrl offline import minari PATH --out LOG.mcap``.

The data set is read with the ``minari`` package's own reader (``pip install pbrl[offline]``):
``PATH`` is a data set folder (the one holding ``data/metadata.json`` and ``data/main_data.hdf5``,
e.g. ``~/.minari/datasets/mujoco/halfcheetah/expert-v0``) or its ``data`` folder. No data-set hub
is asked: only local files are read.

Every step of every episode goes into TrajectoryChunks on ``traj/minari``, packed as a live actor
packs them (:meth:`actors.actor.Actor._publish`): ``chunk_steps`` steps a chunk, one stream, so a
chunk may end inside an episode and hold the start of the next; the next observation is stored
where an episode ends (or the chunk does), the env reward is the data set's reward,
terminated/truncated are as recorded, the episode id is the data set's, the policy version is -1
(the behaviour policy is unknown) and the reset seed is the episode's where the data set has one.
The log's ``pbrl.config`` names the env for the learner and the reward service, so ``pbrl offline
policy``, ``pbrl offline reward``, ``pbrl report``, ``pbrl replay`` and ``pbrl log info`` read it
as any run's log. The env is ``--env`` when given, else the data set's env spec id, which pbrl must
be able to build (pbrl.envs); its observation and action spaces must be the data set's.

The log is written beside ``--out`` first and linked into place at the end: an existing log is
never overwritten, and a failed import leaves nothing behind.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import re
import socket
import time
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Iterator

import numpy as np

from pbrl import envs
from pbrl.bus import schema as S
from pbrl.config import ConfigError
from pbrl.log.reader import segments
from pbrl.log.recorder import LogWriter, package_versions
from pbrl.bus.topics import Topics, check_name

ACTOR_ID = "minari"
CHUNK_STEPS = 64            # a live actor's default chunk (actors.config.ActorConfig.chunk_steps)
STEP_NS = 1_000_000         # log time between two env steps: 1 ms (the data set has no clock)
METADATA_FILE = "metadata.json"


class MinariImportError(ConfigError):
    """A data set that cannot be imported; the text names the problem and what to do."""


@dataclass
class _Dataset:
    path: Path          # the data folder (metadata.json, main_data.hdf5)
    dataset: object     # minari.MinariDataset
    metadata: dict
    dataset_id: str
    env_spec_id: str
    env_kwargs: dict
    seeds: dict         # episode id -> reset seed (episodes with one)


def _data_folder(path: Path) -> Path:
    if not path.exists():
        raise MinariImportError(f"{path}: no such folder; give a Minari data set folder (the one "
                           f"holding data/{METADATA_FILE}) or its data folder")
    if not path.is_dir():
        raise MinariImportError(f"{path} is a file, not a Minari data set folder: give the folder "
                           f"holding data/{METADATA_FILE} (or the data folder itself)")
    for folder in (path / "data", path):
        if (folder / METADATA_FILE).is_file():
            return folder
    raise MinariImportError(f"{path} is not a Minari data set: it has no {METADATA_FILE} (nor "
                       f"data/{METADATA_FILE}); give the data set's folder, e.g. "
                       "~/.minari/datasets/<namespace>/<name>-v0")


def _open(path: Path) -> _Dataset:
    try:
        import minari
        from minari.dataset.minari_storage import MinariStorage
    except ModuleNotFoundError as exc:
        raise MinariImportError(f"reading Minari data sets needs the minari package ({exc}): "
                           "pip install 'pbrl[offline]'") from None
    data = _data_folder(path)
    try:
        raw = MinariStorage.read_raw_metadata(data)
    except (ValueError, OSError, json.JSONDecodeError) as exc:
        raise MinariImportError(f"{data / METADATA_FILE} is not readable Minari metadata ({exc}): "
                           "the data set is damaged; copy or download it again") from None
    missing = [k for k in ("dataset_id", "data_format", "total_episodes", "total_steps") if k not in raw]
    if missing:
        raise MinariImportError(f"{data / METADATA_FILE} lacks {', '.join(missing)}: not the metadata "
                           "of a Minari data set (or a damaged one); copy or download it again")
    fmt = raw["data_format"]
    if fmt == "hdf5" and not (data / "main_data.hdf5").is_file():
        raise MinariImportError(f"{data} has no main_data.hdf5, the data file its {METADATA_FILE} "
                           "announces: the data set is incomplete; copy or download it again")
    try:
        dataset = minari.MinariDataset(data)
    except (ModuleNotFoundError, ImportError) as exc:
        raise MinariImportError(f"reading the {fmt!r} data format of {data} needs a package that is not "
                           f"installed ({exc}); pbrl[offline] installs h5py for the hdf5 format")
    except Exception as exc:  # minari raises ValueError, KeyError, AssertionError, OSError, ...
        raise MinariImportError(f"{data}: minari cannot read this data set ({type(exc).__name__}: "
                           f"{exc}); it is damaged or of an unsupported Minari version") from None
    spec = dataset.env_spec
    seeds = {}
    try:
        for m in dataset.storage.get_episode_metadata(dataset.episode_indices):
            if m.get("seed") is not None:
                seeds[int(m["id"])] = int(m["seed"])
    except Exception as exc:
        raise MinariImportError(f"{data}: the data file is damaged or truncated ({type(exc).__name__}: "
                           f"{exc}); copy or download the data set again") from None
    return _Dataset(data, dataset, raw, str(raw["dataset_id"]),
                    spec.id if spec is not None else "", dict(spec.kwargs) if spec is not None else {},
                    seeds)


def _choose_env(ds: _Dataset, env: str | None) -> str:
    if env:
        if not envs.registered(env):
            raise MinariImportError(f"--env {env!r} is not an env pbrl can build (pbrl.envs): give a "
                               "gymnasium id or a pbrl env spec")
        return envs.key(env)
    if ds.env_spec_id:
        spec = {"id": ds.env_spec_id, "kwargs": ds.env_kwargs} if ds.env_kwargs else ds.env_spec_id
        for candidate in (spec, ds.env_spec_id):
            try:
                if envs.registered(candidate):
                    return envs.key(candidate)
            except ConfigError:
                continue
        raise MinariImportError(f"the data set's env {ds.env_spec_id!r} is not one pbrl can build "
                           "(pbrl.envs); install its package or name an equivalent env with --env")
    raise MinariImportError(f"{ds.path}: the data set names no env (no env_spec in its metadata); "
                       "name the env its episodes come from with --env")


def _space_shapes(ds: _Dataset, env_key: str) -> tuple[bool, tuple, tuple]:
    """Whether actions are discrete, the obs shape and the action shape (checked against the env)."""
    import gymnasium as gym

    obs_space, act_space = ds.dataset.observation_space, ds.dataset.action_space
    if not isinstance(obs_space, gym.spaces.Box):
        raise MinariImportError(f"{ds.path}: observations are {type(obs_space).__name__}; pbrl imports "
                           "Box (array) observations only")
    if not isinstance(act_space, (gym.spaces.Box, gym.spaces.Discrete)):
        raise MinariImportError(f"{ds.path}: actions are {type(act_space).__name__}; pbrl imports Box or "
                           "Discrete actions only")
    env = envs.make(env_key)
    try:
        e_obs, e_act = env.observation_space, env.action_space
    finally:
        env.close()
    if tuple(e_obs.shape) != tuple(obs_space.shape) or type(e_act) is not type(act_space) \
            or tuple(e_act.shape or ()) != tuple(act_space.shape or ()) \
            or getattr(e_act, "n", None) != getattr(act_space, "n", None):
        raise MinariImportError(f"env {env_key} has observations {e_obs} and actions {e_act}; the data "
                           f"set has {obs_space} and {act_space}: name the data set's env with --env")
    return isinstance(act_space, gym.spaces.Discrete), tuple(obs_space.shape), tuple(act_space.shape or ())


def _episodes(ds: _Dataset) -> Iterator:
    """The data set's episodes, checked: T+1 observations for T actions, rewards and flags."""
    steps = episodes = 0
    it = ds.dataset.iterate_episodes()
    while True:
        try:
            ep = next(it)
        except StopIteration:
            break
        except Exception as exc:  # h5py: OSError/KeyError on a damaged file
            raise MinariImportError(f"{ds.path}: episode {episodes} cannot be read ({type(exc).__name__}: "
                               f"{exc}): the data file is damaged or truncated; copy or download "
                               "the data set again") from None
        if not isinstance(ep.observations, np.ndarray) or not isinstance(ep.actions, np.ndarray):
            raise MinariImportError(f"{ds.path}: episode {ep.id} has structured observations or actions; "
                               "pbrl imports arrays only")
        T = len(ep.rewards)
        lengths = {"observations": len(ep.observations) - 1, "actions": len(ep.actions),
                   "terminations": len(ep.terminations), "truncations": len(ep.truncations)}
        wrong = {k: v for k, v in lengths.items() if v != T}
        if wrong or T == 0:
            raise MinariImportError(
                f"{ds.path}: episode {ep.id} has mismatched lengths: {T} rewards, "
                f"{len(ep.observations)} observations (expected {T + 1}), {len(ep.actions)} actions, "
                f"{len(ep.terminations)} terminations, {len(ep.truncations)} truncations; the data "
                "set is damaged: copy or download it again")
        steps += T
        episodes += 1
        yield ep
    if episodes != int(ds.metadata["total_episodes"]) or steps != int(ds.metadata["total_steps"]):
        raise MinariImportError(f"{ds.path}: the data file holds {episodes} episodes of {steps} steps, its "
                           f"{METADATA_FILE} says {ds.metadata['total_episodes']} of "
                           f"{ds.metadata['total_steps']}; the data set is damaged: copy or download "
                           "it again")


def _success(infos, T: int) -> np.ndarray | None:
    """The episode's per-step info["success"] (Meta-World's, as an actor logs it), or None. Minari
    keeps T + 1 infos (the reset's first): step t's is infos[t + 1]."""
    value = infos.get("success") if isinstance(infos, dict) else None
    if not isinstance(value, np.ndarray) or value.ndim != 1:
        return None
    if len(value) == T + 1:
        return value[1:]
    return value if len(value) == T else None


class _Chunker:
    """Packs steps into TrajectoryChunks as a live actor does (actors.actor.Actor._step_one and
    _publish), one stream of ``chunk_steps`` steps a chunk."""

    def __init__(self, env_key: str, discrete: bool, chunk_steps: int, with_seeds: bool):
        self.env_key, self.discrete, self.chunk_steps, self.with_seeds = env_key, discrete, chunk_steps, with_seeds
        self._clear()

    def _clear(self) -> None:
        self.rows = {k: [] for k in ("obs", "action", "env_reward", "terminated", "truncated",
                                     "episode_id", "episode_step", "reset_seed", "success")}
        self.next_obs, self.next_obs_step = [], []

    def __len__(self) -> int:
        return len(self.rows["obs"])

    def step(self, obs, action, reward, terminated, truncated, episode_id, episode_step, seed,
             next_obs, episode_ends: bool, success: bool | None = None) -> S.TrajectoryChunk | None:
        r = self.rows
        if success is not None:
            r["success"].append(success)
        r["obs"].append(obs)
        r["action"].append(action)
        r["env_reward"].append(reward)
        r["terminated"].append(terminated)
        r["truncated"].append(truncated)
        r["episode_id"].append(episode_id)
        r["episode_step"].append(episode_step)
        r["reset_seed"].append(seed)
        # where the stream's next step is not this one's next observation: the episode ends (the
        # data set's own end of an episode, whatever its flags say) or the chunk does
        if terminated or truncated or episode_ends or len(self) == self.chunk_steps:
            self.next_obs.append(next_obs)
            self.next_obs_step.append(len(self) - 1)
        return self.publish() if len(self) == self.chunk_steps else None

    def publish(self) -> S.TrajectoryChunk | None:
        if not len(self):
            return None
        r = self.rows
        chunk = S.TrajectoryChunk(env_id=self.env_key, env_index=0)
        S.pack(np.asarray(r["obs"], np.float32), chunk.obs)
        S.pack(np.asarray(r["action"], np.int64 if self.discrete else np.float32), chunk.action)
        S.pack(np.asarray(r["env_reward"], np.float32), chunk.env_reward)
        S.pack(np.asarray(r["terminated"], bool), chunk.terminated)
        S.pack(np.asarray(r["truncated"], bool), chunk.truncated)
        S.pack(np.asarray(r["episode_id"], np.int64), chunk.episode_id)
        S.pack(np.asarray(r["episode_step"], np.int64), chunk.episode_step)
        S.pack(np.full(len(self), -1, np.int64), chunk.policy_version)   # behaviour policy unknown
        S.pack(np.asarray(self.next_obs_step, np.int64), chunk.next_obs_step)
        S.pack(np.asarray(self.next_obs, np.float32), chunk.next_obs)
        if self.with_seeds:
            S.pack(np.asarray(r["reset_seed"], np.int64), chunk.reset_seed)
        if len(r["success"]) == len(self):   # as an actor: only where every step has one
            S.pack(np.asarray(r["success"], bool), chunk.success)
        self._clear()
        return chunk


def default_run_id(dataset_id: str) -> str:
    """The data set id as a run id (pbrl.bus.topics.check_name): 'mujoco/hopper/expert-v0' ->
    'mujoco_hopper_expert-v0'."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", dataset_id).strip("_") or "minari"
    return check_name("run id", name)


def _target(out: str | Path) -> Path:
    out = Path(out)
    if out.is_dir():
        out = out / "log.mcap"
    if out.exists() or segments(out):
        raise MinariImportError(f"{out} exists: a log is never overwritten; give a new --out path "
                           "(or move the old log away)")
    if not out.parent.is_dir():
        raise MinariImportError(f"{out.parent}: no such folder for --out; create it first")
    return out


def _link_new(src: Path, dst: Path) -> None:
    """Put the finished log in place without overwriting one that appeared meanwhile: a hard link
    (refused when ``dst`` exists), or where the file system has none, a rename after a check."""
    try:
        os.link(src, dst)
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
            raise
        if dst.exists():
            raise FileExistsError(str(dst)) from None
        os.rename(src, dst)


def import_minari(path: str | Path, out: str | Path, run_id: str | None = None,
                  env: str | None = None, chunk_steps: int = CHUNK_STEPS) -> dict:
    """Write the Minari data set at ``path`` as a pbrl log at ``out``; returns what was imported:
    {"out", "run_id", "env", "dataset_id", "episodes", "steps", "chunks", "topics"}."""
    if chunk_steps < 1:
        raise MinariImportError(f"chunk_steps must be at least 1, not {chunk_steps}")
    target = _target(out)
    ds = _open(Path(path))
    try:
        run_id = check_name("run id", run_id) if run_id else default_run_id(ds.dataset_id)
    except ValueError as exc:
        raise MinariImportError(f"--run: {exc}") from None
    env_key = _choose_env(ds, env)
    discrete, _, _ = _space_shapes(ds, env_key)
    topics = Topics(run_id)
    key = topics.traj(ACTOR_ID)
    with_seeds = len(ds.seeds) == int(ds.metadata["total_episodes"])
    chunker = _Chunker(env_key, discrete, chunk_steps, with_seeds)
    total_steps = int(ds.metadata["total_steps"])
    incarnation = S.new_incarnation()
    start_ns = time.time_ns() - total_steps * STEP_NS    # the log ends when the import ran
    partial = target.with_name(f".{target.name}.importing-{os.getpid()}")
    writer = LogWriter(partial, reserve=None)
    chunks = steps = episodes = 0

    def write(chunk: S.TrajectoryChunk | None) -> None:
        nonlocal chunks
        if chunk is None:
            return
        S.stamp(chunk.header, run_id, ACTOR_ID, seq=chunks, incarnation=incarnation)
        chunk.header.stamp_ns = start_ns + steps * STEP_NS
        writer.write(key, S.TrajectoryChunk, S.encode(chunk), chunk.header.stamp_ns,
                     chunk.header.stamp_ns, chunks)
        chunks += 1

    try:
        versions = package_versions()
        for name in ("minari", "h5py"):
            try:
                versions[name] = importlib_metadata.version(name)
            except importlib_metadata.PackageNotFoundError:
                versions[name] = "not installed"
        writer.metadata("pbrl.run", {
            "run_id": run_id, "started_ns": start_ns, "host": socket.gethostname(),
            "recorder": "pbrl offline import minari", "segment": 0, "incarnation": incarnation,
        })
        writer.metadata("pbrl.versions", versions)
        section = {"env": env_key}
        writer.metadata("pbrl.config", {"json": json.dumps(
            {"actor": dict(section), "learner": dict(section), "reward_service": dict(section)},
            sort_keys=True)})
        md = ds.metadata
        writer.metadata("pbrl.import", {
            "source": "minari", "path": str(ds.path.resolve()), "dataset_id": ds.dataset_id,
            "minari_version": md.get("minari_version", ""), "env_spec": md.get("env_spec", ""),
            "algorithm_name": md.get("algorithm_name", ""), "total_episodes": md["total_episodes"],
            "total_steps": md["total_steps"], "actor": ACTOR_ID, "chunk_steps": chunk_steps,
        })
        for ep in _episodes(ds):
            eid = int(ep.id)
            seed = ds.seeds.get(eid, 0)
            T = len(ep.rewards)
            success = _success(ep.infos, T)
            for t in range(T):
                steps += 1
                write(chunker.step(ep.observations[t], ep.actions[t], float(ep.rewards[t]),
                                   bool(ep.terminations[t]), bool(ep.truncations[t]), eid, t, seed,
                                   ep.observations[t + 1], t == T - 1,
                                   None if success is None else bool(success[t])))
            episodes += 1
        write(chunker.publish())
        writer.finish()
        _link_new(partial, target)
    except FileExistsError:
        raise MinariImportError(f"{target} exists: a log is never overwritten; give a new --out path") from None
    finally:
        writer.finish()
        partial.unlink(missing_ok=True)   # linked into place, or a failed import's: never kept
    return {"out": str(target), "run_id": run_id, "env": env_key, "dataset_id": ds.dataset_id,
            "episodes": episodes, "steps": steps, "chunks": chunks, "topics": {key: chunks}}


def main(argv: list[str] | None = None) -> int:
    """``pbrl offline import minari PATH --out LOG.mcap [--run ID] [--env SPEC]``."""
    p = argparse.ArgumentParser(prog="pbrl offline import minari", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", help="a local Minari data set folder (holding data/metadata.json), or its data folder")
    p.add_argument("--out", required=True, help="the log to write, e.g. runs/NAME/log.mcap (must not exist)")
    p.add_argument("--run", help="the log's run id (default: the data set id, e.g. mujoco_hopper_expert-v0)")
    p.add_argument("--env", help="the env the episodes come from (a pbrl env spec; default: the data "
                                 "set's env spec id)")
    p.add_argument("--chunk-steps", type=int, default=CHUNK_STEPS,
                   help=f"steps per trajectory chunk (default {CHUNK_STEPS}, as a live actor)")
    args = p.parse_args(argv)
    s = import_minari(args.path, args.out, run_id=args.run, env=args.env, chunk_steps=args.chunk_steps)
    print(f"imported {s['dataset_id']}: {s['episodes']:,} episodes, {s['steps']:,} steps of "
          f"{s['env']} into {s['out']} (run {s['run_id']})")
    for topic, count in s["topics"].items():
        print(f"  {topic}  {count:,} TrajectoryChunk")
    return 0
