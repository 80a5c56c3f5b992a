"""Clips for every env: MuJoCo-based envs (gymnasium's, DeepMind Control) re-rendered from their
physics state, the others (classic control) re-simulated from the episode's reset seed and actions,
each checked against frames the test renders itself with an env of its own; and the page showing
both kinds in a real Chromium."""

from __future__ import annotations

import io
import threading
import time
from contextlib import contextmanager

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

from pbrl import envs
from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig
from labeler.render import ClipRenderer
from procs.query_server import parse_parameters
from reward_service.queries import QueryBook
from reward_service.store import StateStore
from test_labeler_web import chromium, frames_of, join, start_page  # noqa: F401  (chromium: a fixture)

NEITHER = "this env's clips can be neither re-rendered nor re-simulated"
NOT_DETERMINISTIC = "is not deterministic from seed and actions"


def strip_frames(clip) -> np.ndarray:
    """The clip's JPEG strip as frames [n, height, width, 3] (int, for differences)."""
    strip = np.asarray(Image.open(io.BytesIO(clip.jpeg)).convert("RGB"), np.int16)
    assert strip.shape == (clip.frames * clip.height, clip.width, 3)
    return strip.reshape(clip.frames, clip.height, clip.width, 3)


def assert_same_frames(got: np.ndarray, want: np.ndarray) -> None:
    """Frame by frame within JPEG's loss; and where the scene moves between expected frames t and
    t±1, frame t is the one shown there (a clip a step off fails)."""
    want = want.astype(np.int16)
    assert got.shape == want.shape, (got.shape, want.shape)
    err = np.abs(got - want).mean(axis=(1, 2, 3))
    assert err.max() < 2.0, err
    checked = 0
    for t in range(len(want)):
        for u in (t - 1, t + 1):
            if not 0 <= u < len(want):
                continue
            moved = np.abs(want[t] - want[u]).max(axis=-1) > 40
            if moved.sum() >= 20:
                own = np.abs(got[t][moved] - want[t][moved]).mean()
                other = np.abs(got[t][moved] - want[u][moved]).mean()
                assert own < other / 2, f"frame {t} looks like {u} where they differ: {own:.1f} vs {other:.1f}"
                checked += 1
    assert checked >= len(want) // 2, f"the expected frames hardly move ({checked} checks): a weak test"


def cartpole_segment(seed: int, start: int, horizon: int, *, pad: int = 0,
                     falls: bool = False) -> tuple[S.Segment, np.ndarray]:
    """A segment of a CartPole-v1 episode reset with ``seed``, from episode step ``start``, built
    as the reward service builds one (prefix actions, reset seed), with the frames of its steps
    rendered by the env that ran it. ``falls``: push right until the pole falls; ``pad``: that
    many copies of the last step (the service's short_tail: pad)."""
    env = gym.make("CartPole-v1", render_mode="rgb_array")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {"obs": [], "action": [], "env_reward": [], "frame": []}
    for t in range(start + horizon):
        # a balancing push now and then a random one: the episode lasts and the cart moves
        action = 1 if falls else int(obs[2] + 0.5 * obs[3] > 0) if rng.random() > 0.3 else int(rng.integers(2))
        rows["obs"].append(np.asarray(obs, np.float32))
        rows["frame"].append(env.render())
        rows["action"].append(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        rows["env_reward"].append(reward)
        if terminated or truncated:
            assert falls and t >= start, f"CartPole episode of seed {seed} ended at step {t}"
            break
    else:
        assert not falls, "the pole did not fall"
    env.close()
    rows = {k: np.asarray(v) for k, v in rows.items()}
    tail = {k: v[start:] for k, v in rows.items()}
    if pad:
        tail = {k: np.concatenate([v, np.repeat(v[-1:], pad, axis=0)]) for k, v in tail.items()}
    seg = S.Segment(source_id="actor-0", episode_id=seed, start_step=start, reset_seed=seed)
    S.pack(tail["obs"], seg.obs)
    S.pack(tail["action"].astype(np.int64), seg.action)
    S.pack(tail["env_reward"].astype(np.float32), seg.env_reward)
    if start:
        S.pack(rows["action"][:start].astype(np.int64), seg.prefix_action)
    return seg, tail["frame"]


def dmc_segment(env_id: str, seed: int, start: int, horizon: int, width: int, height: int):
    """A segment of a DeepMind Control episode with its physics state per step (as the actor
    records it), the frames its own env rendered and the episode's actions before it."""
    env = envs.make(env_id, render_mode="rgb_array", width=width, height=height)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    data = env.unwrapped.data
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "env_reward", "qpos", "qvel", "sim_time", "frame")}
    prefix = []
    for t in range(start + horizon):
        # pushed one way then the other, with noise: the cart moves visibly from step to step
        push = 1.0 if (t // 15) % 2 == 0 else -1.0
        action = np.clip(push + 0.3 * env.action_space.sample(), -1, 1).astype(np.float32)
        if t < start:
            prefix.append(action)
        else:
            rows["obs"].append(np.asarray(obs, np.float32))
            rows["qpos"].append(data.qpos.copy())
            rows["qvel"].append(data.qvel.copy())
            rows["sim_time"].append(float(data.time))
            rows["frame"].append(env.render())
            rows["action"].append(action)
        obs, reward, _, _, _ = env.step(action)
        if t >= start:
            rows["env_reward"].append(reward)
    env.close()
    seg = S.Segment(source_id="actor-0", episode_id=seed, start_step=start, reset_seed=-1)
    for name, dtype in (("obs", np.float32), ("action", np.float32), ("env_reward", np.float32),
                        ("qpos", np.float64), ("qvel", np.float64), ("sim_time", np.float64)):
        S.pack(np.asarray(rows[name], dtype), getattr(seg, name))
    return seg, np.asarray(rows["frame"]), np.asarray(prefix, np.float32).reshape(start, *env.action_space.shape)


@pytest.fixture
def renderer():
    r = ClipRenderer(jpeg_quality=95)
    yield r
    r.close()


@pytest.mark.timeout(60)
def test_cartpole_clip_is_resimulated_from_seed_and_actions():
    seg, frames = cartpole_segment(seed=11, start=20, horizon=30)
    native = ClipRenderer(600, 400, jpeg_quality=95)   # CartPole's own size: frames as rendered
    try:
        clip = native.render("CartPole-v1", seg)
        assert (clip.frames, clip.fps, clip.width, clip.height) == (30, 50.0, 600, 400)
        assert_same_frames(strip_frames(clip), frames)
    finally:
        native.close()

    small = ClipRenderer(240, 240, jpeg_quality=95)    # scaled to fit, aspect kept: white bands
    try:
        got = strip_frames(small.render("CartPole-v1", seg))
    finally:
        small.close()
    assert got.shape == (30, 240, 240, 3)
    scaled = [np.asarray(Image.fromarray(f).resize((240, 160), Image.Resampling.LANCZOS), np.int16)
              for f in frames]
    assert np.abs(got[:, 40:200] - np.asarray(scaled)).mean() < 2.0
    assert (got[:, :38] > 245).all() and (got[:, 202:] > 245).all(), "no white band above and below"


@pytest.mark.timeout(60)
def test_a_wrong_seed_or_a_changed_action_is_refused_as_not_deterministic(renderer):
    seg, _ = cartpole_segment(seed=11, start=20, horizon=30)
    renderer.render("CartPole-v1", seg)   # the segment as recorded renders

    wrong_seed = S.Segment()
    wrong_seed.CopyFrom(seg)
    wrong_seed.reset_seed = 12
    with pytest.raises(ValueError, match=NOT_DETERMINISTIC) as err:
        renderer.render("CartPole-v1", wrong_seed)
    assert "reset seed 12" in str(err.value) and "at segment step 0 " in str(err.value)

    actions = S.unpack(seg.action).copy()
    actions[10] = 1 - actions[10]
    changed = S.Segment()
    changed.CopyFrom(seg)
    S.pack(actions, changed.action)
    with pytest.raises(ValueError, match=NOT_DETERMINISTIC) as err:
        renderer.render("CartPole-v1", changed)
    assert "at segment step 11 (episode step 31)" in str(err.value), err.value

    prefix = S.unpack(seg.prefix_action).copy()
    prefix[5] = 1 - prefix[5]
    S.pack(prefix, changed.prefix_action)
    S.pack(S.unpack(seg.action), changed.action)
    with pytest.raises(ValueError, match=NOT_DETERMINISTIC) as err:
        renderer.render("CartPole-v1", changed)
    assert "at segment step 0 " in str(err.value), err.value

    missing = S.Segment()
    missing.CopyFrom(seg)
    missing.ClearField("prefix_action")
    with pytest.raises(ValueError, match="starts at episode step 20 but carries 0 prefix actions"):
        renderer.render("CartPole-v1", missing)


@pytest.mark.timeout(60)
def test_a_padded_tail_after_the_episode_ended_repeats_the_last_frame():
    seg, frames = cartpole_segment(seed=3, start=2, horizon=50, falls=True, pad=5)
    native = ClipRenderer(600, 400, jpeg_quality=95)
    try:
        got = strip_frames(native.render("CartPole-v1", seg))
    finally:
        native.close()
    assert len(got) == len(frames)
    assert np.abs(got[-6:] - frames[-1].astype(np.int16)).mean() < 2.0
    assert_same_frames(got[:-5], frames[:-5])


@pytest.mark.timeout(60)
def test_a_segment_with_neither_physics_state_nor_seed_says_so_plainly(renderer):
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    seg = S.Segment(start_step=0, reset_seed=-1)
    S.pack(np.asarray([obs] * 4, np.float32), seg.obs)
    S.pack(np.zeros((4, 1), np.float32), seg.action)
    S.pack(np.zeros(4, np.float32), seg.env_reward)
    with pytest.raises(ValueError, match=NEITHER) as err:
        renderer.render("Pendulum-v1", seg)
    text = str(err.value)
    assert text.startswith("Pendulum-v1: ") and "no physics state (qpos/qvel)" in text
    assert "no reset seed" in text, text


class _NoPictures(gym.Env):
    """An env with no rgb_array rendering (text only)."""

    metadata = {"render_modes": ["ansi"]}

    def __init__(self, render_mode=None):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {}

    def render(self):
        return "a text picture" if self.render_mode == "ansi" else None


@pytest.mark.timeout(60)
@pytest.mark.filterwarnings("ignore:.*render_mode='rgb_array' that is not in the possible render_modes")
def test_an_env_that_cannot_render_rgb_array_says_so_plainly(renderer):
    if "pbrl-test/NoPictures-v0" not in gym.registry:
        gym.register("pbrl-test/NoPictures-v0", entry_point=_NoPictures)
    seg = S.Segment(start_step=0, reset_seed=1)
    S.pack(np.zeros((3, 2), np.float32), seg.obs)
    S.pack(np.zeros(3, np.int64), seg.action)
    S.pack(np.zeros(3, np.float32), seg.env_reward)
    with pytest.raises(ValueError, match=NEITHER) as err:
        renderer.render("pbrl-test/NoPictures-v0", seg)
    assert "does not render rgb_array frames" in str(err.value)
    assert "its render modes: ['ansi']" in str(err.value), err.value


@pytest.mark.timeout(120)
def test_dmc_clip_is_rerendered_from_physics_state_and_resimulated_from_its_seed(renderer):
    seg, frames, prefix = dmc_segment("dmc:cartpole-swingup", seed=5, start=30, horizon=20,
                                      width=240, height=240)
    clip = renderer.render("dmc:cartpole-swingup", seg)
    assert (clip.frames, clip.width, clip.height) == (20, 240, 240)
    assert clip.fps == pytest.approx(100.0)   # the suite's 10 ms control step, from sim_time
    assert_same_frames(strip_frames(clip), frames)

    # without its physics state, the same segment re-simulated from its seed and actions
    resim = S.Segment()
    resim.CopyFrom(seg)
    for name in ("qpos", "qvel", "sim_time"):
        resim.ClearField(name)
    resim.reset_seed = 5
    S.pack(prefix, resim.prefix_action)
    again = renderer.render("dmc:cartpole-swingup", resim)
    assert again.fps == pytest.approx(100.0)   # the env's dt
    assert_same_frames(strip_frames(again), frames)


@pytest.mark.timeout(60)
def test_the_camera_follows_a_mujoco_robot_that_runs_far(renderer):
    """HalfCheetah 25 m down the track is still in the picture (gymnasium's own free camera stays
    at the start, where its clips showed an empty floor)."""
    env = gym.make("HalfCheetah-v5")
    env.reset(seed=0)
    qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
    env.close()
    seg = S.Segment(start_step=0, reset_seed=-1)
    positions = np.stack([qpos, qpos])
    positions[1, 0] += 25.0   # rootx
    S.pack(positions, seg.qpos)
    S.pack(np.stack([qvel, qvel]), seg.qvel)
    S.pack(np.zeros((2, 17), np.float32), seg.obs)
    S.pack(np.zeros((2, 6), np.float32), seg.action)
    S.pack(np.zeros(2, np.float32), seg.env_reward)
    frames = strip_frames(renderer.render("HalfCheetah-v5", seg))
    robot = ((frames[..., 0] - frames[..., 2] > 60) & (frames[..., 0] > 100)).sum(axis=(1, 2))  # its tan body
    assert robot[0] > 300 and robot[1] > 0.8 * robot[0], robot


def _serve(bus: Bus, queries: list[S.PreferenceQuery], state_dir, budget: int, stop: threading.Event,
           answered: list) -> None:
    """The reward service's side of the query protocol, with its own QueryBook, as
    tests/procs/query_server.py serves it (which builds MuJoCo queries only)."""
    book = QueryBook(StateStore(str(state_dir)))
    book.add(queries)
    server = bus.serve(bus.topics.queries_next_all)
    labels = bus.subscribe(bus.topics.labels_all, S.Label)
    acks = {}
    try:
        while not stop.is_set():
            request = server.get(timeout=0.02)
            if request is not None:
                params = parse_parameters(str(request.parameters))
                leased = book.lease(str(request.key_expr).rsplit("/", 1)[-1], float(params["lease_s"]))
                if leased is not None:
                    bus.reply(request, leased)
                request.drop()
            got = labels.get(timeout=0.02)
            if got is not None:
                labeler = got.key.rsplit("/", 1)[-1]
                reason = book.answer(got.msg, labeler).refusal
                if labeler not in acks:
                    acks[labeler] = bus.publisher(bus.topics.acks(labeler))
                acks[labeler].put(S.LabelAck(
                    query_id=got.msg.query_id, labeler_id=labeler, accepted=not reason, reason=reason,
                    labels_total=book.answered, queue_length=book.queue_length, budget_total=budget))
                answered.append((got.msg, reason))
    finally:
        book.store.close()


@contextmanager
def serving(router: str, run_id: str, queries: list[S.PreferenceQuery], state_dir, budget: int = 10):
    answered: list = []
    stop = threading.Event()
    with Bus(BusConfig(connect=[router]), run_id, role="reward-service", process_id="reward-service") as bus:
        thread = threading.Thread(target=_serve, args=(bus, queries, state_dir, budget, stop, answered),
                                  daemon=True)
        thread.start()
        try:
            yield answered
        finally:
            stop.set()
            thread.join(timeout=5)   # before the bus closes: zenoh must not be called while it does


def query(query_id: str, env_id: str, left: S.Segment, right: S.Segment) -> S.PreferenceQuery:
    q = S.PreferenceQuery(query_id=query_id, model_version=3, acquisition="uniform", env_id=env_id)
    q.left.CopyFrom(left)
    q.right.CopyFrom(right)
    return q


@pytest.mark.timeout(150)
def test_page_shows_a_resimulated_cartpole_clip_and_a_dmc_clip(procs, router, run_id, chromium, tmp_path):
    horizon = 25
    queries = [
        query("q-0000", "CartPole-v1", cartpole_segment(7, 10, horizon)[0], cartpole_segment(8, 40, horizon)[0]),
        query("q-0001", "dmc:cartpole-swingup", dmc_segment("dmc:cartpole-swingup", 1, 0, horizon, 240, 240)[0],
              dmc_segment("dmc:cartpole-swingup", 2, 50, horizon, 240, 240)[0]),
    ]
    with serving(router, run_id, queries, tmp_path / "state") as answered:
        _, port = start_page(procs, router, run_id, "--port", "0")
        page = join(chromium, f"http://127.0.0.1:{port}/", "dora")
        for expected, key in (("q-0000", "ArrowLeft"), ("q-0001", "ArrowRight")):
            page.wait_for_function(f"window.pbrl.current !== null && window.pbrl.current.query_id === '{expected}'",
                                   timeout=45_000)
            shown = page.evaluate("window.pbrl.current")
            assert shown["left"]["frames"] == shown["right"]["frames"] == horizon
            for side in ("left", "right"):
                assert len(set(frames_of(page, side, count=3, pause=0.2))) >= 2, \
                    f"the {side} clip of {shown['env_id']} is not playing"
            page.keyboard.press(key)
            deadline = time.monotonic() + 15
            while not any(label.query_id == expected for label, _ in answered):
                assert time.monotonic() < deadline, f"no label for {expected}"
                time.sleep(0.05)
    got = {label.query_id: (label.choice, reason) for label, reason in answered}
    assert got == {"q-0000": (S.Choice.LEFT, ""), "q-0001": (S.Choice.RIGHT, "")}, got
