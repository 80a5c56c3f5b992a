"""Env specs: how every role names and builds the run's environment, the same way.

An env is named by a spec, written in a config as a string or an ``env:`` mapping:

    env: Hopper-v5                                  # a gymnasium id
    env: dmc:walker-walk                            # DeepMind Control (pbrl.envs.suites)
    env: metaworld:button-press-v3                  # Meta-World, one fixed seeded task
    env: MiniGrid-LavaGapS7-v0                      # MiniGrid (Dict observation, flattened)
    env: {id: Hopper-v5, kwargs: {forward_reward_weight: 2.0}, wrappers: [{TimeLimit: {max_episode_steps: 200}}]}

or on the command line ``--env Hopper-v5 --env-kwargs '{"forward_reward_weight": 2.0}'
--env-wrapper FlattenObservation``. :func:`key` turns a spec into its canonical string (the id alone when
it has no kwargs and no wrappers, else compact JSON with sorted keys): that string is the run's
env id in every message, and :func:`make` builds the env from it. Wrappers come from a fixed list
of gymnasium's (:data:`WRAPPERS`), each a name or ``{Name: {kwarg: value}}``.

A Dict observation is flattened in sorted key order: a Box entry flattened, a Discrete entry one-hot,
other entries (MiniGrid's text ``mission``) dropped. So MiniGrid's observation is
``one_hot(direction, 4) ++ image.flatten()``.

pbrl's own ids: the fixed-horizon MuJoCo tasks below and the thesis's gridworld
(``pbrl/LavaGrid-v0``, :mod:`pbrl.envs.gridworld`).

On Hopper, Walker2d and Ant an episode ends when the robot is unhealthy, so any roughly constant
reward teaches it to stay up and collect the alive bonus: the termination leaks the reward, and a
preference run there cannot show what its labels bought (its zero-label control learns too).
These ids run the same tasks for their full 1,000 steps (``terminate_when_unhealthy=False``):

    pbrl/Hopper-fixed-v5   pbrl/Walker2d-fixed-v5   pbrl/Ant-fixed-v5
"""

from __future__ import annotations

# no gymnasium at import: configs check their env specs with parse/key without loading it
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from pbrl.config import ConfigError

FIXED_HORIZON = {"Hopper-v5": "pbrl/Hopper-fixed-v5", "Walker2d-v5": "pbrl/Walker2d-fixed-v5",
                 "Ant-v5": "pbrl/Ant-fixed-v5"}
SUITES = ("dmc:", "metaworld:")
WRAPPERS = ("RescaleAction", "FlattenObservation", "FrameStackObservation",
            "TimeAwareObservation", "TimeLimit")
SUITE_KWARGS = {"dmc:": ("action_repeat",), "metaworld:": ("task_index", "task_seed")}
MAX_KEY_CHARS = 2000


class EnvSpecError(ConfigError):
    """An env spec that names no env pbrl can build; the text says what to write instead."""


def register() -> None:
    import gymnasium as gym

    from pbrl.envs import gridworld

    gridworld.register()
    for base, fixed in FIXED_HORIZON.items():
        if fixed in gym.registry:
            continue
        spec = gym.spec(base)
        gym.register(fixed, entry_point=spec.entry_point, max_episode_steps=spec.max_episode_steps,
                     kwargs={**spec.kwargs, "terminate_when_unhealthy": False})


def _register_minigrid(env_id: str) -> None:
    if env_id.startswith(("MiniGrid-", "BabyAI-")):
        try:
            import minigrid  # noqa: F401  (registers its ids with gymnasium)
        except ImportError:
            raise EnvSpecError(f"{env_id} needs minigrid: pip install minigrid==3.3.0 "
                               "(pip install -e '.[suites]')") from None


def _json_value(value: Any, where: str) -> Any:
    """Kwargs travel in every message's env id: plain JSON only."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if not np.isfinite(value):
            raise EnvSpecError(f"{where} is {value}: env kwargs must be finite")
        return value
    if isinstance(value, (list, tuple)):
        return [_json_value(v, where) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _json_value(v, f"{where}.{k}") for k, v in value.items()}
    raise EnvSpecError(f"{where} is a {type(value).__name__}: env kwargs must be JSON values "
                       "(numbers, strings, booleans, lists, mappings)")


def _wrapper(item: Any) -> str | dict:
    if isinstance(item, str):
        name, kwargs = item, {}
    elif isinstance(item, Mapping) and len(item) == 1:
        name, kwargs = next(iter(item.items()))
        if not isinstance(kwargs, Mapping):
            raise EnvSpecError(f"wrapper {name}: its arguments must be a mapping, not {kwargs!r}")
    else:
        raise EnvSpecError(f"wrapper {item!r}: write a name (FlattenObservation) or {{Name: {{arg: value}}}}")
    if name not in WRAPPERS:
        raise EnvSpecError(f"wrapper {name!r} is not one pbrl applies; it knows {', '.join(WRAPPERS)}")
    kwargs = _json_value(dict(kwargs), f"wrapper {name}")
    return {name: kwargs} if kwargs else name


def parse(spec: str | Mapping) -> tuple[str, dict, list]:
    """(id, kwargs, wrappers) of a spec: an id, a canonical key, or an ``env:`` mapping."""
    if isinstance(spec, str):
        text = spec.strip()
        if len(text) > MAX_KEY_CHARS:
            raise EnvSpecError(f"env spec of {len(text)} characters: at most {MAX_KEY_CHARS}")
        if text.startswith("{"):
            try:
                spec = json.loads(text)
            except json.JSONDecodeError as exc:
                raise EnvSpecError(f"env spec {text[:80]!r} is not valid JSON: {exc}") from None
        else:
            spec = {"id": text}
    if not isinstance(spec, Mapping):
        raise EnvSpecError(f"env spec must be an id or a mapping with id, kwargs, wrappers; got {spec!r}")
    unknown = set(spec) - {"id", "kwargs", "wrappers"}
    if unknown:
        raise EnvSpecError(f"env spec has unknown keys {sorted(unknown)}: it takes id, kwargs, wrappers")
    env_id = spec.get("id")
    if not isinstance(env_id, str) or not env_id:
        raise EnvSpecError("env spec needs an id, e.g. Hopper-v5, dmc:walker-walk, metaworld:button-press-v3")
    kwargs = spec.get("kwargs") or {}
    if not isinstance(kwargs, Mapping):
        raise EnvSpecError(f"env kwargs must be a mapping, not {kwargs!r}")
    kwargs = _json_value(dict(kwargs), "env kwargs")
    wrappers = spec.get("wrappers") or []
    if isinstance(wrappers, (str, Mapping)):
        wrappers = [wrappers]
    wrappers = [_wrapper(w) for w in wrappers]
    suite = next((s for s in SUITES if env_id.startswith(s)), None)
    if suite is None and ":" in env_id:
        # gym.make("module:Env") imports the module: a spec from a config or the wire never may
        raise EnvSpecError(f"env id {env_id[:80]!r}: ids with a module part are not imported; "
                           "register the env with gymnasium, or use dmc:DOMAIN-TASK / metaworld:TASK-v3")
    if suite is not None:
        extra = set(kwargs) - set(SUITE_KWARGS[suite])
        if extra:
            raise EnvSpecError(f"{env_id} takes the kwargs {', '.join(SUITE_KWARGS[suite])}, "
                               f"not {sorted(extra)}")
    return env_id, kwargs, wrappers


def key(spec: str | Mapping) -> str:
    """The canonical string of a spec: the same env gives the same key in every role."""
    env_id, kwargs, wrappers = parse(spec)
    if not kwargs and not wrappers:
        return env_id
    out: dict[str, Any] = {"id": env_id}
    if kwargs:
        out["kwargs"] = kwargs
    if wrappers:
        out["wrappers"] = wrappers
    return json.dumps(out, sort_keys=True, separators=(",", ":"))


def registered(spec: str | Mapping) -> bool:
    """Whether a spec names an env pbrl can build (without building it)."""
    import gymnasium as gym

    try:
        env_id, _, _ = parse(spec)
    except EnvSpecError:
        return False
    if env_id.startswith("dmc:"):
        domain, _, task = env_id[4:].partition("-")
        from dm_control import suite

        return (domain, task.replace("-", "_")) in suite.ALL_TASKS
    if env_id.startswith("metaworld:"):
        try:
            import metaworld
        except ImportError:
            return False
        return env_id[len("metaworld:"):] in metaworld.MT1.ENV_NAMES
    register()
    try:
        _register_minigrid(env_id)
    except EnvSpecError:
        return False
    return env_id in gym.registry


def make(spec: str | Mapping, **render_kwargs):
    """Build the env a spec names. ``render_kwargs``: render_mode, and width/height where the env
    takes them (MuJoCo-based envs)."""
    import gymnasium as gym

    from pbrl.envs.suites import FlattenDictObservation

    env_id, kwargs, wrappers = parse(spec)
    if env_id.startswith("dmc:"):
        from pbrl.envs.suites import DMCEnv

        domain, _, task = env_id[4:].partition("-")
        try:
            env = DMCEnv(domain, task.replace("-", "_"), **kwargs, **render_kwargs)
        except ImportError:
            raise EnvSpecError("dmc: envs need dm_control: pip install -e '.[suites]'") from None
        except ValueError as exc:
            raise EnvSpecError(str(exc)) from None
    elif env_id.startswith("metaworld:"):
        from pbrl.envs.suites import make_metaworld

        try:
            env = make_metaworld(env_id[len("metaworld:"):], **kwargs, **render_kwargs)
        except ValueError as exc:
            raise EnvSpecError(str(exc)) from None
    else:
        register()
        _register_minigrid(env_id)
        try:
            env = gym.make(env_id, **kwargs, **render_kwargs)
        except gym.error.Error as exc:
            raise EnvSpecError(f"cannot make {env_id!r}: {exc}") from None
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = FlattenDictObservation(env)
    for item in wrappers:
        name, args = (item, {}) if isinstance(item, str) else next(iter(item.items()))
        env = getattr(gym.wrappers, name)(env, **args)
    return env


def physics(env) -> Any | None:
    """The MuJoCo-based env under the wrappers (it has data.qpos, data.qvel and set_state), or None."""
    base = env.unwrapped
    data = getattr(base, "data", None)
    return base if data is not None and hasattr(data, "qpos") and hasattr(base, "set_state") else None
