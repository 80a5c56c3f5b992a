"""Everything that arrives over the bus is untrusted: one check per message type, and the counter
of what was refused.

A check raises :class:`Refused` (a :class:`~pbrl.bus.schema.MessageError`) with a short ``reason``
slug (``shape``, ``nonfinite``, ``too_big``, ``spec``, ...) and a text that names the problem:

    check_chunk(chunk, topic, env=EnvSpec.of("Hopper-v5"))
    check_metrics(metrics, topic)

A role counts each refusal by topic and reason in its :class:`Refusals` (published with its
metrics as ``refused/<topic>/<reason>``) and goes on; :meth:`Refusals.guard` does the same for any
exception raised while handling one message, so one bad input never ends a role.
"""

from __future__ import annotations

import json
import logging
import math
import time
import traceback
from dataclasses import dataclass

import numpy as np

from pbrl import envs
from pbrl.algorithms import POLICY_LEARNERS
from pbrl.bus import schema as S
from pbrl.bus.topics import PER_SOURCE

log = logging.getLogger(__name__)

MAX_CHUNK_STEPS = 10_000       # steps of one TrajectoryChunk
MAX_ID_CHARS = 128             # query ids, labeler ids, roles carried in a message
MAX_HIDDEN_UNITS = 8192        # per layer of a policy or reward net described by a spec
MAX_HIDDEN_LAYERS = 16
MAX_MEMBERS = 256              # reward ensemble members
MAX_DIM = 1 << 20              # observation or action size a spec may declare
MAX_WINDOW_CHUNKS = 4096       # a FlowControl window
MAX_METRIC_STEP = (1 << 63) - 1


class RoleFailure(RuntimeError):
    """A failure of the role's own state (its bus session closed, say), never an input's fault:
    :meth:`Refusals.guard` lets it through."""


class Refused(S.MessageError):
    """A message that decodes but must not be used; ``reason`` is the counter's slug."""

    def __init__(self, topic: str, reason: str, problem: str):
        self.reason = reason
        super().__init__(topic, problem)


def topic_kind(key: str) -> str:
    """'pbrl/run/traj/actor-0' -> 'traj'; 'pbrl/run/policy/weights' -> 'policy/weights'.
    (Per-source keys are folded, so a stranger inventing ids cannot grow the counters.)"""
    parts = key.split("/")[2:] if key.startswith("pbrl/") else key.split("/")
    if not parts:
        return "unknown"
    if parts[0] in PER_SOURCE:
        return parts[0]
    return "/".join(parts[:2])[:64]


class ThrottledLog:
    """Warnings of one kind at most once a second: bad input must not flood a role's log."""

    EVERY_S = 1.0

    def __init__(self, logger: logging.Logger):
        self.logger = logger
        self._logged_at: dict[str, float] = {}

    def warning(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._logged_at.get(kind, -math.inf) >= self.EVERY_S:
            self._logged_at[kind] = now
            self.logger.warning("%s", text)


def source_name(source_id: str) -> str:
    """A sender's id as a counter may name it: plain and short, or 'other' (ids come from the wire)."""
    plain = source_id and len(source_id) <= 64 and all(c.isalnum() or c in "-_." for c in source_id)
    return source_id if plain else "other"


class Refusals:
    """Counts of refused messages and of errors while handling one, by topic and reason; each
    reason is logged at most once a second (errors with their traceback the first time)."""

    def __init__(self):
        self.counts: dict[str, int] = {}
        self._log = ThrottledLog(log)
        self._tracebacks: set[str] = set()

    def count(self, key: str, reason: str, text: str = "") -> None:
        name = f"refused/{topic_kind(key)}/{reason}"
        self.counts[name] = self.counts.get(name, 0) + 1
        self._log.warning(name, f"{text or name} ({name}: {self.counts[name]} so far)")

    def refuse(self, exc: S.MessageError, key: str = "") -> None:
        self.count(key or exc.topic, getattr(exc, "reason", "undecodable"), str(exc))

    def error(self, key: str, exc: BaseException) -> None:
        """An exception raised while handling one message of ``key``: counted, traceback once."""
        reason = f"error_{type(exc).__name__}"
        name = f"refused/{topic_kind(key)}/{reason}"
        if name not in self._tracebacks:
            self._tracebacks.add(name)
            log.error("error while handling a message on %s (the role goes on):\n%s", key,
                      "".join(traceback.format_exception(exc)))
        self.count(key, reason, f"{type(exc).__name__} while handling a message on {key}: {exc}")

    def guard(self, key: str) -> "_Guard":
        """``with refusals.guard(key): handle(msg)``: a refusal or error is counted, not raised.
        A :class:`RoleFailure` (a closed bus), an OSError (the role's disk or files) and
        KeyboardInterrupt still propagate."""
        return _Guard(self, key)

    def as_metrics(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.counts.items()}


class _Guard:
    def __init__(self, refusals: Refusals, key: str):
        self.refusals = refusals
        self.key = key

    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is None:
            return False
        # the role's own state failing (a closed bus, a journal or disk error) is not an input's fault
        if not isinstance(exc, Exception) or isinstance(exc, (RoleFailure, OSError)):
            return False
        if isinstance(exc, S.MessageError):
            self.refusals.refuse(exc, self.key)
        else:
            self.refusals.error(self.key, exc)
        return True


# ---------------------------------------------------------------------------- what a role knows


@dataclass(frozen=True)
class EnvSpec:
    """The sizes of a run's environment that messages must agree with."""

    env_id: str
    obs_shape: tuple[int, ...]
    act_shape: tuple[int, ...]     # () for discrete actions
    discrete: bool
    n_actions: int = 0             # discrete actions
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    nq: int = 0                    # MuJoCo state sizes (0: not a MuJoCo env)
    nv: int = 0

    @property
    def obs_dim(self) -> int:
        return math.prod(self.obs_shape)

    @property
    def act_dim(self) -> int:
        return self.n_actions if self.discrete else math.prod(self.act_shape)

    @classmethod
    def of_env(cls, env, env_id: str) -> "EnvSpec":
        """The sizes of ``env``, built by ``pbrl.envs.make(env_id)``."""
        import gymnasium as gym

        obs, act = env.observation_space, env.action_space
        if not isinstance(obs, gym.spaces.Box):
            raise ValueError(f"observation space {obs} is not a Box: pbrl needs vector observations")
        physics = envs.physics(env)
        nq, nv = (len(physics.data.qpos), len(physics.data.qvel)) if physics is not None else (0, 0)
        if isinstance(act, gym.spaces.Discrete):
            return cls(env_id, tuple(obs.shape), (), True, int(act.n), nq=nq, nv=nv)
        if not isinstance(act, gym.spaces.Box):
            raise ValueError(f"action space {act} is neither Box nor Discrete")
        return cls(env_id, tuple(obs.shape), tuple(act.shape), False, 0,
                   tuple(float(x) for x in act.low.reshape(-1)),
                   tuple(float(x) for x in act.high.reshape(-1)), nq, nv)

    @classmethod
    def of(cls, env_id: str) -> "EnvSpec":
        env = envs.make(check_env_id(env_id, "env"))
        try:
            return cls.of_env(env, env_id)
        finally:
            env.close()


def check_env_id(env_id: str, topic: str) -> str:
    """An env id from the wire is a canonical env spec (pbrl.envs.key) of an env pbrl can build:
    a registered gymnasium id or a suite's, never ``module:Env`` (``gym.make`` would import any
    module a sender names)."""
    try:
        canonical = isinstance(env_id, str) and envs.key(env_id) == env_id
    except envs.EnvSpecError:
        canonical = False
    if not canonical or not envs.registered(env_id):
        raise Refused(topic, "env", f"env id {str(env_id)[:80]!r} is not an env pbrl can build (a "
                                    "registered gymnasium id, dmc:, metaworld:, or a canonical "
                                    "env spec; ids with a module part are never imported)")
    return env_id


# ---------------------------------------------------------------------------- helpers


def _array(msg: S.Array, name: str, topic: str, kinds: str, required: bool = True) -> np.ndarray | None:
    if not msg.dtype:
        if required:
            raise Refused(topic, "missing", f"{name} is missing")
        return None
    shape = tuple(msg.shape)
    if any(d > MAX_DIM * MAX_CHUNK_STEPS for d in shape):
        raise Refused(topic, "shape", f"{name} declares shape {list(shape)[:8]}: too large")
    arr = S.unpack(msg, name, topic)
    if arr.dtype.kind not in kinds:
        raise Refused(topic, "dtype", f"{name} has dtype {arr.dtype}, expected kind {kinds!r}")
    return arr


def _finite(arr: np.ndarray, name: str, topic: str) -> None:
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        raise Refused(topic, "nonfinite", f"{name} holds NaN or infinite values")


def _steps(arr: np.ndarray, name: str, steps: int, topic: str) -> None:
    if arr.ndim == 0 or arr.shape[0] != steps:
        raise Refused(topic, "shape", f"{name} has shape {list(arr.shape)}, the chunk has {steps} steps")


def _text(value: str, name: str, topic: str) -> None:
    if len(value) > MAX_ID_CHARS:
        raise Refused(topic, "too_big", f"{name} is {len(value)} characters long (at most {MAX_ID_CHARS})")


def _json_spec(text: str, topic: str) -> dict:
    if len(text) > 1 << 16:
        raise Refused(topic, "spec", f"spec_json is {len(text)} bytes long")
    try:
        spec = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise Refused(topic, "spec", f"spec_json is not JSON ({exc})") from None
    if not isinstance(spec, dict):
        raise Refused(topic, "spec", "spec_json is not a JSON object")
    return spec


def _int(spec: dict, key: str, topic: str, low: int, high: int) -> int:
    value = spec.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise Refused(topic, "spec", f"spec {key} must be an integer in [{low}, {high}], not {value!r}")
    return value


def _hidden(spec: dict, key: str, topic: str) -> list[int]:
    value = spec.get(key)
    if not isinstance(value, list) or not 1 <= len(value) <= MAX_HIDDEN_LAYERS or not all(
            isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= MAX_HIDDEN_UNITS for h in value):
        raise Refused(topic, "spec", f"spec {key} must be 1..{MAX_HIDDEN_LAYERS} layer sizes in "
                                     f"[1, {MAX_HIDDEN_UNITS}], not {str(value)[:80]}")
    return value


def _tensors_finite(items, topic: str) -> None:
    for item in items:
        arr = _array(item.array, item.name[:40], topic, "fiub")
        _finite(arr, item.name[:40], topic)


# ---------------------------------------------------------------------------- the checks


def check_chunk(chunk: S.TrajectoryChunk, topic: str, env: EnvSpec | None = None,
                max_steps: int = MAX_CHUNK_STEPS) -> None:
    """Per-step arrays agree with each other, with the next-observation index and (given ``env``)
    with the environment's sizes; observations, actions and rewards are finite."""
    obs = _array(chunk.obs, "obs", topic, "f")
    if obs.ndim < 2 or obs.shape[0] < 1:
        raise Refused(topic, "shape", f"obs has shape {list(obs.shape)}: expected [T>=1, *obs_shape]")
    steps = obs.shape[0]
    if steps > max_steps:
        raise Refused(topic, "too_big", f"chunk has {steps} steps (at most {max_steps})")
    action = _array(chunk.action, "action", topic, "fiu")
    _steps(action, "action", steps, topic)
    for name, kinds in (("env_reward", "f"), ("terminated", "b"), ("truncated", "b"),
                        ("episode_id", "iu"), ("episode_step", "iu"), ("policy_version", "iu")):
        arr = _array(getattr(chunk, name), name, topic, kinds)
        if arr.shape != (steps,):
            raise Refused(topic, "shape", f"{name} has shape {list(arr.shape)}, expected [{steps}]")
        _finite(arr, name, topic)
    for name in ("qpos", "qvel", "sim_time", "log_prob"):
        arr = _array(getattr(chunk, name), name, topic, "f", required=False)
        if arr is not None and arr.size:
            _steps(arr, name, steps, topic)
            _finite(arr, name, topic)
    for name, kinds in (("reset_seed", "iu"), ("success", "b")):
        arr = _array(getattr(chunk, name), name, topic, kinds, required=False)
        if arr is not None and arr.size and arr.shape != (steps,):
            raise Refused(topic, "shape", f"{name} has shape {list(arr.shape)}, expected [{steps}]")
    at = _array(chunk.next_obs_step, "next_obs_step", topic, "iu")
    next_obs = _array(chunk.next_obs, "next_obs", topic, "f")
    if at.ndim != 1 or next_obs.shape != (len(at), *obs.shape[1:]):
        raise Refused(topic, "shape", f"next_obs has shape {list(next_obs.shape)} for "
                                      f"{at.size} next_obs_step entries of obs {list(obs.shape[1:])}")
    if at.size and (at.min() < 0 or at.max() >= steps or len(np.unique(at)) != len(at)):
        raise Refused(topic, "shape", "next_obs_step holds steps outside the chunk or repeats one")
    if steps - 1 not in set(at.tolist()):
        raise Refused(topic, "shape", "chunk lacks the next observation of its last step")
    _finite(obs, "obs", topic)
    _finite(next_obs, "next_obs", topic)
    _finite(action, "action", topic)
    if env is None:
        return
    if chunk.env_id != env.env_id:
        raise Refused(topic, "env", f"chunk is of env {chunk.env_id[:80]!r}, this run's is {env.env_id!r}")
    if tuple(obs.shape[1:]) != env.obs_shape:
        raise Refused(topic, "shape", f"obs per step is {list(obs.shape[1:])}, {env.env_id} has "
                                      f"{list(env.obs_shape)}")
    if env.discrete:
        if action.dtype.kind not in "iu" or action.shape != (steps,) or (
                action.size and (action.min() < 0 or action.max() >= env.n_actions)):
            raise Refused(topic, "shape", f"actions must be [T] integers in [0, {env.n_actions})")
    elif tuple(action.shape[1:]) != env.act_shape or action.dtype.kind != "f":
        raise Refused(topic, "shape", f"action per step is {list(action.shape[1:])} of {action.dtype}, "
                                      f"{env.env_id} has float {list(env.act_shape)}")
    for name, size in (("qpos", env.nq), ("qvel", env.nv)):
        arr = S.unpack(getattr(chunk, name), name, topic)
        if arr.size and arr.shape != (steps, size):
            raise Refused(topic, "shape", f"{name} has shape {list(arr.shape)}, {env.env_id} has "
                                          f"[{steps}, {size}]")


POLICY_SPEC_KEYS = {"algo", "obs_dim", "act_dim", "discrete", "hidden", "action_low", "action_high",
                    "obs_norm"}


def check_policy_spec(msg: S.PolicyWeights, topic: str, env: EnvSpec | None = None) -> dict:
    """The policy a PolicyWeights describes is one pbrl can build, and (given ``env``) acts in it."""
    spec = _json_spec(msg.spec_json, topic)
    algo = spec.get("algo")
    if not isinstance(algo, str) or algo not in POLICY_LEARNERS or algo != msg.algo:
        raise Refused(topic, "spec", f"policy algo {str(algo)[:20]!r} (message says {msg.algo[:20]!r}) "
                                     f"is not {' or '.join(POLICY_LEARNERS)}")
    obs_dim = _int(spec, "obs_dim", topic, 1, MAX_DIM)
    act_dim = _int(spec, "act_dim", topic, 1, MAX_DIM)
    _hidden(spec, "hidden", topic)
    discrete = spec.get("discrete", False)
    if not isinstance(discrete, bool):
        raise Refused(topic, "spec", f"spec discrete must be true or false, not {discrete!r}")
    if discrete and not POLICY_LEARNERS[algo].discrete_actions:
        raise Refused(topic, "spec", f"{algo} has no policy network for discrete actions")
    obs_norm = spec.get("obs_norm", False)  # absent in specs from before observation normalisers
    if not isinstance(obs_norm, bool):
        raise Refused(topic, "spec", f"spec obs_norm must be true or false, not {str(obs_norm)[:20]!r}")
    bounds = [spec.get("action_low", []), spec.get("action_high", [])]
    if not discrete and not all(isinstance(b, list) and len(b) == act_dim and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in b)
            for b in bounds):
        raise Refused(topic, "spec", f"spec action bounds must be {act_dim} finite numbers each")
    unknown = set(spec) - POLICY_SPEC_KEYS
    if unknown:
        raise Refused(topic, "spec", f"spec has unknown keys {sorted(unknown)[:5]}")
    if env is not None:
        same = (obs_dim == env.obs_dim and act_dim == env.act_dim and discrete == env.discrete and (
            discrete or (tuple(map(float, bounds[0])) == env.action_low
                         and tuple(map(float, bounds[1])) == env.action_high)))
        if not same:
            raise Refused(topic, "env", f"policy for obs {obs_dim}, actions {act_dim} "
                                        f"({'discrete' if discrete else 'continuous'}) does not act in "
                                        f"{env.env_id} (obs {env.obs_dim}, actions {env.act_dim})")
    _tensors_finite(msg.tensors, topic)
    return spec


def check_reward_spec(msg: S.RewardModelSnapshot, topic: str, env: EnvSpec | None = None) -> dict:
    """A RewardModelSnapshot describes an ensemble pbrl can build, for ``env``'s sizes."""
    from pbrl.nets.reward import SPEC_KIND

    spec = _json_spec(msg.spec_json, topic)
    if spec.get("kind") != SPEC_KIND:
        raise Refused(topic, "spec", f"reward model kind {str(spec.get('kind'))[:40]!r} is not {SPEC_KIND!r}")
    obs_dim = _int(spec, "obs_dim", topic, 1, MAX_DIM)
    act_dim = _int(spec, "act_dim", topic, 0, MAX_DIM)
    _int(spec, "members", topic, 1, MAX_MEMBERS)
    _hidden(spec, "hidden", topic)
    state_only = spec.get("state_only")
    if not isinstance(state_only, bool) or (not state_only and act_dim < 1):
        raise Refused(topic, "spec", f"spec state_only must be true or false (with act_dim >= 1 when "
                                     f"false), not {state_only!r}")
    if not (math.isfinite(msg.norm_mean) and math.isfinite(msg.norm_std) and msg.norm_std > 0):
        raise Refused(topic, "nonfinite", f"normaliser ({msg.norm_mean}, {msg.norm_std}) is not usable")
    if env is not None and (obs_dim != env.obs_dim or (not state_only and act_dim != env.act_dim)):
        raise Refused(topic, "env", f"reward model for obs {obs_dim}, actions {act_dim} does not fit "
                                    f"{env.env_id} (obs {env.obs_dim}, actions {env.act_dim})")
    _tensors_finite(msg.tensors, topic)
    return spec


def check_predict_request(req: S.RewardPredictRequest, topic: str, max_rows: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(obs, action or None) of a predict request within ``max_rows`` rows, finite."""
    rows = int(req.obs.shape[0]) if req.obs.shape else 0
    if rows > max_rows or (req.action.shape and int(req.action.shape[0]) > max_rows):
        raise Refused(topic, "too_big", f"request of {max(rows, *(req.action.shape[:1] or [0]))} rows: "
                                        f"at most {max_rows} per request (max_predict_rows); split it")
    obs = _array(req.obs, "obs", topic, "fiu")
    action = _array(req.action, "action", topic, "fiu", required=False)
    _finite(obs, "obs", topic)
    if action is not None:
        _finite(action, "action", topic)
    return obs, action


def check_label(label: S.Label, topic: str) -> None:
    _text(label.query_id, "query_id", topic)
    _text(label.labeler_id, "labeler_id", topic)
    _text(label.teacher, "teacher", topic)
    if label.choice not in S.Choice.values():
        raise Refused(topic, "enum", f"choice {label.choice} is not a Choice")
    if not math.isfinite(label.response_time_s):
        raise Refused(topic, "nonfinite", "response_time_s is not finite")


def check_flow_control(msg: S.FlowControl, topic: str) -> None:
    if msg.window_chunks > MAX_WINDOW_CHUNKS:
        raise Refused(topic, "too_big", f"window of {msg.window_chunks} chunks (at most {MAX_WINDOW_CHUNKS})")
    for credit in msg.credits:
        if credit.granted_seq > credit.received_seq + 1 + max(msg.window_chunks, 1):
            raise Refused(topic, "range", f"credit of {credit.source_id[:40]} grants past its window")


def check_metrics(msg: S.Metrics, topic: str) -> None:
    _text(msg.role, "role", topic)
    if msg.step > MAX_METRIC_STEP:
        raise Refused(topic, "range", f"step {msg.step} is out of range")
    if len(msg.values) > 4096:
        raise Refused(topic, "too_big", f"{len(msg.values)} metric values (at most 4096)")
    for name in msg.values:
        if len(name) > 200:
            raise Refused(topic, "too_big", "a metric name is over 200 characters")


def check_status(msg: S.ProcessStatus, topic: str) -> None:
    if msg.state not in S.ProcessStatus.State.values():
        raise Refused(topic, "enum", f"state {msg.state} is not a ProcessStatus.State")
    _text(msg.role, "role", topic)


MAX_EPISODE_STEPS = 100_000   # a re-simulated segment's prefix


def check_segment(seg: S.Segment, name: str, topic: str) -> int:
    """A segment's per-step arrays agree; returns its length."""
    obs = _array(seg.obs, f"{name}.obs", topic, "f")
    if obs.ndim < 2 or not 1 <= obs.shape[0] <= MAX_CHUNK_STEPS:
        raise Refused(topic, "shape", f"{name}.obs has shape {list(obs.shape)}")
    steps = obs.shape[0]
    _finite(obs, f"{name}.obs", topic)
    for field, kinds, required in (("action", "fiu", True), ("env_reward", "f", True),
                                   ("qpos", "f", False), ("qvel", "f", False), ("sim_time", "f", False)):
        arr = _array(getattr(seg, field), f"{name}.{field}", topic, kinds, required)
        if arr is not None and arr.size:
            _steps(arr, f"{name}.{field}", steps, topic)
            _finite(arr, f"{name}.{field}", topic)
    prefix = _array(seg.prefix_action, f"{name}.prefix_action", topic, "fiu", required=False)
    if prefix is not None and prefix.size:
        action = S.unpack(seg.action, f"{name}.action", topic)
        if prefix.shape[1:] != action.shape[1:] or prefix.shape[0] != seg.start_step:
            raise Refused(topic, "shape", f"{name}.prefix_action has shape {list(prefix.shape)}: "
                                          f"expected [{seg.start_step}, *{list(action.shape[1:])}]")
        if prefix.shape[0] > MAX_EPISODE_STEPS:
            raise Refused(topic, "too_big", f"{name}.prefix_action has {prefix.shape[0]} steps "
                                            f"(at most {MAX_EPISODE_STEPS})")
        _finite(prefix, f"{name}.prefix_action", topic)
    return steps


def check_query(q: S.PreferenceQuery, topic: str) -> None:
    _text(q.query_id, "query_id", topic)
    check_env_id(q.env_id, topic)
    if check_segment(q.left, "left", topic) != check_segment(q.right, "right", topic):
        raise Refused(topic, "shape", "the two segments differ in length")
