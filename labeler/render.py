"""Clips for the labeling page: a segment rendered headless to one JPEG strip.

Two ways to get a segment's frames:

- re-rendered: a MuJoCo-based env (gymnasium's MuJoCo tasks, ``dmc:``, ``metaworld:``) is set to
  each step's physics state (the segment's qpos, qvel) and rendered;
- re-simulated: any other env (classic control, grid worlds) is reset with the episode's seed
  (``Segment.reset_seed``), stepped through the episode's actions before the segment
  (``prefix_action``) and then through the segment's own, a frame rendered at each step's
  observation. Every re-simulated observation is checked against the recorded one, so a clip
  never shows something other than what the annotator is asked to judge.

The page gets each clip as a single JPEG with the frames stacked top to bottom ([H·height, width])
and plays it by drawing one band at a time: one request and one decode per clip. Frames of an env
that renders its own size (classic control: 600x400) are scaled to fit the clip, aspect kept.

MuJoCo renders through EGL (``MUJOCO_GL=egl``, the default set here); with Mesa's software GL,
shadows and reflections cost most of the frame time, so they are off unless configured.
A renderer's GL contexts belong to the thread that created them: use one renderer from one thread.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass

import numpy as np

from pbrl.bus.schema import Segment, unpack

os.environ.setdefault("MUJOCO_GL", "egl")
# classic control draws with pygame: no display, no sound, no "XDG_RUNTIME_DIR" complaints
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

JPEG_MAX_SIDE = 65500
# re-simulated observations against the recorded ones (float32 on the wire)
OBS_RTOL = 1e-4
OBS_ATOL = 1e-4


@dataclass
class Clip:
    jpeg: bytes      # frames stacked vertically
    frames: int
    fps: float
    width: int
    height: int


def _cannot(env_id: str, why: str) -> ValueError:
    return ValueError(f"{env_id}: this env's clips can be neither re-rendered nor re-simulated: {why}")


class ClipRenderer:
    def __init__(self, width: int = 240, height: int = 240, shadows: bool = False,
                 reflections: bool = False, jpeg_quality: int = 80):
        self.width, self.height = width, height
        self.shadows, self.reflections = shadows, reflections
        self.jpeg_quality = jpeg_quality
        self._envs: dict = {}
        self._follow: dict = {}   # env id -> (viewer, data, body) whose camera follows the body

    def _env(self, env_id: str):
        env = self._envs.get(env_id)
        if env is not None:
            return env
        from pbrl import envs

        try:
            try:
                env = envs.make(env_id, render_mode="rgb_array", width=self.width, height=self.height)
            except TypeError as exc:
                if "width" not in str(exc) and "height" not in str(exc):
                    raise
                env = envs.make(env_id, render_mode="rgb_array")  # renders its own size
        except Exception as exc:  # gymnasium's, a suite's or pbrl's own: all name the problem
            raise ValueError(f"cannot make env {env_id!r} to render its clips: {exc}") from None
        modes = env.metadata.get("render_modes")
        if modes is not None and "rgb_array" not in modes:
            env.close()
            raise _cannot(env_id, f"it does not render rgb_array frames (its render modes: {modes})")
        try:
            env.reset(seed=0)
            frame = env.render()  # for MuJoCo: creates the offscreen viewer and GL context in this thread
        except Exception as exc:
            env.close()
            raise _cannot(env_id, f"it fails to render an rgb_array frame ({type(exc).__name__}: "
                                  f"{exc})") from None
        if not (isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[2] in (3, 4)):
            env.close()
            raise _cannot(env_id, f"it does not render rgb_array frames (render() gave "
                                  f"{type(frame).__name__}, not an [height, width, 3] array)")
        viewer = getattr(getattr(env.unwrapped, "mujoco_renderer", None), "viewer", None)
        if viewer is not None:  # gymnasium's MuJoCo renderer; dm_control and Meta-World have none
            import mujoco

            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.reflections
            body = self._tracked_body(env.unwrapped)
            if body is not None:
                self._follow[env_id] = (viewer, env.unwrapped.data, body)
        self._envs[env_id] = env
        return env

    @staticmethod
    def _tracked_body(base) -> int | None:
        """gymnasium 1.4 renders its MuJoCo tasks with a free camera that stays where the episode
        began (it ignores the config's trackbodyid), so a running robot leaves the picture:
        HalfCheetah's clips late in an episode show an empty floor. The locomotion tasks (those
        with a model camera named "track") get a camera that follows the body their camera config
        names, else the body the track camera sits on."""
        import mujoco

        cam = mujoco.mj_name2id(base.model, mujoco.mjtObj.mjOBJ_CAMERA, "track")
        if cam < 0:
            return None
        body = (getattr(base.mujoco_renderer, "default_cam_config", None) or {}).get("trackbodyid", -1)
        return int(body) if body > 0 else int(base.model.cam_bodyid[cam])

    def _frame(self, env_id: str, env) -> np.ndarray:
        follow = self._follow.get(env_id)
        if follow is not None:
            viewer, data, body = follow
            viewer.cam.lookat[:2] = data.subtree_com[body][:2]   # height as configured
        return env.render()

    def render(self, env_id: str, segment: Segment) -> Clip:
        from pbrl import envs

        obs = unpack(segment.obs, "obs")
        qpos, qvel = unpack(segment.qpos, "qpos"), unpack(segment.qvel, "qvel")
        seeded = segment.HasField("reset_seed") and segment.reset_seed >= 0
        if qpos.size == 0 and not seeded:
            raise _cannot(env_id, "the segment carries no physics state (qpos/qvel) to re-render "
                                  "and no reset seed (reset_seed unset or -1) to re-simulate from; the actor "
                                  "must record one of them")
        env = self._env(env_id)
        physics = envs.physics(env)
        steps = len(obs)
        stride = max(1, math.ceil(steps * self.height / JPEG_MAX_SIDE))
        if qpos.size and physics is not None:
            frames = self._rerender(env_id, env, physics, qpos, qvel, stride)
        elif seeded:
            frames = self._resimulate(env_id, env, segment, obs, stride)
        else:
            raise _cannot(env_id, f"the segment carries qpos/qvel but {env_id} is not a MuJoCo-based "
                                  "env (no model/data/set_state to put them in), and no reset seed "
                                  "(reset_seed unset or -1) to re-simulate from: wrong env_id?")
        strip = np.concatenate([self._fit(f) for f in frames], axis=0)
        return Clip(self._encode(strip), len(frames), self._fps(segment, env) / stride,
                    self.width, self.height)

    def _rerender(self, env_id, env, physics, qpos, qvel, stride) -> list[np.ndarray]:
        if qpos.shape[1:] != (physics.model.nq,) or qvel.shape[1:] != (physics.model.nv,):
            raise ValueError(f"segment qpos {qpos.shape} / qvel {qvel.shape} do not fit {env_id} "
                             f"(nq={physics.model.nq}, nv={physics.model.nv}): wrong env_id?")
        frames = []
        for t in range(0, len(qpos), stride):
            physics.set_state(qpos[t], qvel[t])
            frames.append(self._frame(env_id, env))
        return frames

    def _resimulate(self, env_id, env, segment: Segment, obs, stride) -> list[np.ndarray]:
        """Reset with the episode's seed, step its actions before the segment, then the segment's,
        a frame at each of its observations (before that step's action)."""
        space = env.observation_space
        if obs.shape[1:] != tuple(space.shape or ()):
            raise ValueError(f"segment obs of shape {list(obs.shape[1:])} do not fit {env_id} "
                             f"(observation shape {list(space.shape or ())}): wrong env_id?")
        prefix = unpack(segment.prefix_action, "prefix_action")
        actions = unpack(segment.action, "action")
        start = int(segment.start_step)
        if len(prefix) != start:
            raise ValueError(f"segment of {env_id} starts at episode step {start} but carries "
                             f"{len(prefix)} prefix actions: it cannot be re-simulated from its reset "
                             "seed without every action of the episode before it")
        seed = int(segment.reset_seed)

        def not_deterministic(what: str) -> ValueError:
            return ValueError(
                f"{env_id} is not deterministic from seed and actions: re-simulating the segment "
                f"(reset seed {seed}, {start} prefix actions) {what}; its clips cannot be "
                "re-simulated: record the physics state (qpos/qvel) for it, or check that the "
                "query names the env (and env kwargs) the actor ran")

        current, _ = env.reset(seed=seed)
        for i, action in enumerate(prefix):
            current, _, terminated, truncated, _ = env.step(self._action(env, action))
            if terminated or truncated:
                raise not_deterministic(f"ended the episode at step {i + 1}, before the segment's "
                                        f"first step {start}")
        frames: list[np.ndarray] = []
        for t in range(len(obs)):
            got = np.asarray(current, np.float64).reshape(obs.shape[1:])
            want = obs[t].astype(np.float64)
            off = np.abs(got - want) - (OBS_ATOL + OBS_RTOL * np.abs(want))
            if (off > 0).any():
                raise not_deterministic(
                    f"gives an observation at segment step {t} (episode step {start + t}) that "
                    f"differs from the recorded one by up to {float(np.abs(got - want).max()):.3g}")
            if t % stride == 0:
                frames.append(self._frame(env_id, env))
            if t + 1 == len(obs):
                break  # the last action's outcome is not in the segment
            current, _, terminated, truncated, _ = env.step(self._action(env, actions[t]))
            if terminated or truncated:
                # a padded tail (the reward service's short_tail: pad) repeats the final step
                if (obs[t + 1:] == obs[t]).all():
                    frames += [frames[-1]] * (len(range(0, len(obs), stride)) - len(frames))
                    break
                raise not_deterministic(f"ended the episode at segment step {t + 1}, where the "
                                        "recording goes on")
        return frames

    @staticmethod
    def _action(env, action: np.ndarray):
        import gymnasium as gym

        space = env.action_space
        if isinstance(space, gym.spaces.Discrete):
            return int(np.rint(np.asarray(action).reshape(-1)[0]))
        # the actor steps its env with the action clipped to the space, and records it unclipped
        return np.clip(np.asarray(action, space.dtype).reshape(space.shape), space.low, space.high)

    def _fit(self, frame: np.ndarray) -> np.ndarray:
        """An RGB frame of the clip's size: scaled to fit, aspect kept, the margin in the frame's
        own corner colour (its background)."""
        frame = np.ascontiguousarray(np.asarray(frame)[..., :3], dtype=np.uint8)
        h, w = frame.shape[:2]
        if (h, w) == (self.height, self.width):
            return frame
        from PIL import Image

        scale = min(self.width / w, self.height / h)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        scaled = Image.fromarray(frame).resize(size, Image.Resampling.LANCZOS)
        out = Image.new("RGB", (self.width, self.height), tuple(int(c) for c in frame[0, 0]))
        out.paste(scaled, ((self.width - size[0]) // 2, (self.height - size[1]) // 2))
        return np.asarray(out)

    def _encode(self, strip: np.ndarray) -> bytes:
        from PIL import Image

        out = io.BytesIO()
        Image.fromarray(strip).save(out, "JPEG", quality=self.jpeg_quality)
        return out.getvalue()

    @staticmethod
    def _fps(segment: Segment, env) -> float:
        """Real time: from the segment's sim_time steps, else the env's control period, else the
        frame rate it declares."""
        sim_time = unpack(segment.sim_time, "sim_time")
        steps = np.diff(sim_time) if sim_time.size > 1 else np.empty(0)
        steps = steps[steps > 0]
        if steps.size:
            return 1.0 / float(np.median(steps))
        dt = getattr(env.unwrapped, "dt", None)
        if isinstance(dt, (int, float)) and dt > 0:
            return 1.0 / float(dt)
        return float(env.metadata.get("render_fps") or 30)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._follow.clear()
