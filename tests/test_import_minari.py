"""``pbrl offline import minari``: a local Minari data set becomes an ordinary pbrl log.

The data sets are made here with minari's own writer (create_dataset_from_buffers: the real
on-disk format, metadata.json + main_data.hdf5) from short Pendulum-v1 episodes that a TimeLimit
cuts at different lengths, so chunks of 64 steps split episodes and hold several; the test reads
the data set back independently with h5py.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("minari")
h5py = pytest.importorskip("h5py")

from conftest import REPO  # noqa: E402
from offline.policy import logged_transitions  # noqa: E402
from learner.transitions import chunk_to_transitions  # noqa: E402
from pbrl.config import ConfigError  # noqa: E402
from offline.import_minari import import_minari, main  # noqa: E402
from pbrl.log.reader import LogReader, format_info  # noqa: E402
from pbrl.bus.schema import unpack  # noqa: E402
from reward_service.pool import SegmentPool  # noqa: E402

LENGTHS = (50, 37, 70, 5, 64, 30)    # TimeLimit cuts; 256 steps in all
TERMINATED = 3                       # this episode's last step is recorded as terminated
DATASET_ID = "pendulum/pbrl-test-v0"


def _make_dataset(root: Path, dataset_id: str = DATASET_ID, env_id: str = "Pendulum-v1") -> Path:
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for i, n in enumerate(LENGTHS):
        env = gym.make("Pendulum-v1", max_episode_steps=n)
        env.action_space.seed(i)
        o, _ = env.reset(seed=1000 + i)
        obs, act, rew, term, trunc = [o], [], [], [], []
        while True:
            a = env.action_space.sample()
            o, r, te, tr, _ = env.step(a)
            obs.append(o), act.append(a), rew.append(r), term.append(te), trunc.append(tr)
            if te or tr:
                break
        if i == TERMINATED:
            term[-1], trunc[-1] = True, False
        buffers.append(EpisodeBuffer(id=i, seed=1000 + i, observations=np.array(obs),
                                     actions=np.array(act), rewards=np.array(rew),
                                     terminations=np.array(term), truncations=np.array(trunc),
                                     infos={"success": np.array([False] + [r > -1.0 for r in rew])}))
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = minari.create_dataset_from_buffers(dataset_id, buffers, env=env_id, algorithm_name="random",
                                                    author="pbrl", author_email="pbrl@example.org",
                                                    code_permalink="https://example.org", description="test")
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    return Path(ds.storage.data_path).parent       # the data set folder (holding data/)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return _make_dataset(tmp_path_factory.mktemp("minari"))


@pytest.fixture(scope="module")
def imported(dataset, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run") / "log.mcap"
    return out, import_minari(dataset, out)


def _h5_episodes(dataset: Path) -> list[dict]:
    with h5py.File(dataset / "data" / "main_data.hdf5", "r") as f:
        eps = [f[f"episode_{i}"] for i in range(len(f))]
        return [{k: np.asarray(g[k]) for k in ("observations", "actions", "rewards", "terminations",
                                                "truncations")}
                | {"id": int(g.attrs["id"]), "seed": int(g.attrs["seed"]), "success": np.asarray(g["infos/success"])}
                for g in eps]


def _chunks(out: Path) -> list:
    with LogReader(out) as log:
        return [m for m in log.messages(["traj/*"])]


def test_every_step_round_trips_with_episode_boundaries(dataset, imported):
    out, summary = imported
    eps = _h5_episodes(dataset)
    total = sum(len(e["rewards"]) for e in eps)
    assert summary["episodes"] == len(LENGTHS) and summary["steps"] == total == sum(LENGTHS)
    chunks = _chunks(out)
    assert summary["chunks"] == len(chunks) == -(-total // 64)
    assert {m.topic for m in chunks} == {"pbrl/pendulum_pbrl-test-v0/traj/minari"}
    assert [m.msg.header.seq for m in chunks] == list(range(len(chunks)))
    assert [len(unpack(m.msg.obs)) for m in chunks] == [64] * (total // 64) + ([total % 64] if total % 64 else [])
    assert all(m.msg.env_id == "Pendulum-v1" and m.msg.header.source_id == "minari" for m in chunks)
    times = [m.log_time_ns for m in chunks]
    assert times == sorted(times) and len(set(times)) == len(times)

    def cat(field):
        return np.concatenate([unpack(getattr(m.msg, field)) for m in chunks])

    want = {k: np.concatenate([e[k][:len(e["rewards"])] if k == "observations" else e[k] for e in eps])
            for k in ("observations", "actions", "rewards", "terminations", "truncations")}
    np.testing.assert_array_equal(cat("obs"), want["observations"].astype(np.float32))
    np.testing.assert_array_equal(cat("action"), want["actions"].astype(np.float32))
    np.testing.assert_array_equal(cat("env_reward"), want["rewards"].astype(np.float32))
    np.testing.assert_array_equal(cat("terminated"), want["terminations"])
    np.testing.assert_array_equal(cat("truncated"), want["truncations"])
    assert cat("terminated").sum() == 1 and cat("truncated").sum() == len(LENGTHS) - 1
    np.testing.assert_array_equal(cat("episode_id"), np.concatenate([[e["id"]] * len(e["rewards"]) for e in eps]))
    np.testing.assert_array_equal(cat("episode_step"), np.concatenate([np.arange(len(e["rewards"])) for e in eps]))
    np.testing.assert_array_equal(cat("reset_seed"), np.concatenate([[e["seed"]] * len(e["rewards"]) for e in eps]))
    assert (cat("policy_version") == -1).all()
    # info["success"] as an actor logs it: step t's is Minari's infos[t + 1] (infos[0]: the reset's)
    np.testing.assert_array_equal(cat("success"), np.concatenate([e["success"][1:] for e in eps]))
    assert cat("success").any() and not cat("success").all()
    assert cat("action").dtype == np.float32 and cat("obs").dtype == np.float32
    # chunks split episodes and hold several, as a live actor's stream does
    per_chunk = [set(unpack(m.msg.episode_id).tolist()) for m in chunks]
    assert any(len(ids) > 1 for ids in per_chunk)
    assert any(per_chunk[i] & per_chunk[i + 1] for i in range(len(per_chunk) - 1))
    # next observations: stored where an episode or a chunk ends, exactly those steps
    for m in chunks:
        done = unpack(m.msg.terminated) | unpack(m.msg.truncated)
        expected = sorted(set(np.flatnonzero(done).tolist()) | {len(done) - 1})
        assert unpack(m.msg.next_obs_step).tolist() == expected
    next_obs = np.concatenate([chunk_to_transitions(m.msg)["next", "observation"].numpy() for m in chunks])
    np.testing.assert_array_equal(next_obs, np.concatenate([e["observations"][1:] for e in eps]).astype(np.float32))


def test_the_offline_readers_take_the_log(dataset, imported):
    out, _ = imported
    with LogReader(out) as log:
        s = log.summary()
    assert s.run_id == "pendulum_pbrl-test-v0"
    assert [(t.topic, t.schema) for t in s.topics] == [("pbrl/pendulum_pbrl-test-v0/traj/minari", "pbrl.TrajectoryChunk")]
    assert s.config["learner"]["env"] == s.config["reward_service"]["env"] == "Pendulum-v1"
    assert s.metadata["pbrl.run"]["run_id"] == "pendulum_pbrl-test-v0"
    assert s.metadata["pbrl.import"]["dataset_id"] == DATASET_ID
    assert s.metadata["pbrl.versions"]["minari"] == "0.5.4"
    assert "traj/minari" in format_info(s)
    data, env_id = logged_transitions(str(out))
    assert env_id == "Pendulum-v1" and data.shape[0] == sum(LENGTHS)
    assert int(data["next", "done"].sum()) == len(LENGTHS)
    assert int(data["next", "terminated"].sum()) == 1
    from reward_service.config import RewardServiceConfig
    from offline.reward import service_config

    assert service_config(str(out), {}, "cpu").env == "Pendulum-v1"
    pool = SegmentPool(25, 64, RewardServiceConfig().short_tail)
    for m in _chunks(out):
        pool.add_chunk(m.msg, m.msg.header.source_id, m.msg.header.incarnation)
    assert pool.stats["env_steps"] == sum(LENGTHS) and len(pool) > 0


def test_offline_policy_trains_on_it(imported):
    out, _ = imported
    done = subprocess.run([sys.executable, "-m", "pbrl.cli", "offline", "policy", str(out), "--algo", "iql",
                           "--reward", "env", "--updates", "20", "--set", "eval_episodes=1", "--device", "cpu"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"{sum(LENGTHS)} logged transitions of Pendulum-v1" in done.stdout


def test_cli_prints_what_it_imported_and_takes_the_data_folder(dataset, tmp_path, capsys):
    out = tmp_path / "log.mcap"
    assert main([str(dataset / "data"), "--out", str(out), "--run", "mine", "--env", "Pendulum-v1"]) == 0
    printed = capsys.readouterr().out
    assert f"{len(LENGTHS)} episodes, {sum(LENGTHS)} steps" in printed
    assert "pbrl/mine/traj/minari" in printed
    with LogReader(out) as log:
        assert log.run_id == "mine"
    assert os.listdir(tmp_path) == ["log.mcap"]


def _copy(dataset: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(dataset, tmp_path / "copy"))


def _refused(path, out: Path, match: str, **kwargs) -> str:
    with pytest.raises(ConfigError, match=match) as info:
        import_minari(path, out, **kwargs)
    assert not out.exists() and not [p for p in out.parent.iterdir() if "importing" in p.name]
    return str(info.value)


def test_refuses_a_folder_that_is_not_a_data_set(tmp_path):
    (tmp_path / "empty").mkdir()
    _refused(tmp_path / "empty", tmp_path / "log.mcap", "is not a Minari data set: it has no metadata.json")
    _refused(tmp_path / "nowhere", tmp_path / "log.mcap", "no such folder")


def test_refuses_a_missing_or_truncated_data_file(dataset, tmp_path):
    copy = _copy(dataset, tmp_path)
    data = copy / "data" / "main_data.hdf5"
    whole = data.read_bytes()
    data.write_bytes(whole[:len(whole) // 2])
    _refused(copy, tmp_path / "log.mcap", "damaged or truncated|cannot read|damaged")
    data.unlink()
    _refused(copy, tmp_path / "log.mcap", "has no main_data.hdf5")


def test_refuses_mismatched_lengths(dataset, tmp_path):
    copy = _copy(dataset, tmp_path)
    with h5py.File(copy / "data" / "main_data.hdf5", "a") as f:
        rewards = np.asarray(f["episode_2/rewards"])
        del f["episode_2/rewards"]
        f["episode_2/rewards"] = rewards[:-3]
    _refused(copy, tmp_path / "log.mcap", "episode 2 has mismatched lengths: 67 rewards")
    shutil.rmtree(copy)
    copy = _copy(dataset, tmp_path)
    meta = json.loads((copy / "data" / "metadata.json").read_text())
    meta["total_steps"] += 1
    (copy / "data" / "metadata.json").write_text(json.dumps(meta))
    _refused(copy, tmp_path / "log.mcap", "holds 6 episodes of 256 steps, its metadata.json says 6 of 257")


def test_refuses_an_existing_out(imported, dataset, tmp_path):
    out, _ = imported
    before = out.read_bytes()
    with pytest.raises(ConfigError, match="exists: a log is never overwritten"):
        import_minari(dataset, out)
    assert out.read_bytes() == before
    later = tmp_path / "log.1.mcap"   # a later segment of log.mcap: LogReader would read it with it
    later.write_bytes(b"")
    with pytest.raises(ConfigError, match="exists"):
        import_minari(dataset, tmp_path / "log.mcap")


def test_refuses_an_env_pbrl_cannot_build_unless_named(dataset, tmp_path):
    copy = _copy(dataset, tmp_path)
    meta_file = copy / "data" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    spec = json.loads(meta["env_spec"])
    spec["id"] = "NoSuchEnv-v0"
    meta["env_spec"] = json.dumps(spec)
    meta_file.write_text(json.dumps(meta))
    _refused(copy, tmp_path / "log.mcap", "'NoSuchEnv-v0' is not one pbrl can build.*--env")
    _refused(copy, tmp_path / "log.mcap", "CartPole-v1 has observations", env="CartPole-v1")
    assert import_minari(copy, tmp_path / "log.mcap", env="Pendulum-v1")["env"] == "Pendulum-v1"
