"""Importing a preference label file into a pbrl log (offline.import_labels)."""

from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import dataclass
from datetime import date
from pathlib import Path

import numpy as np
import pytest

from pbrl.bus import schema as S
from offline.import_labels import LabelImportError, import_labels, main
from pbrl.log.labels import read_labels
from pbrl.log.reader import LogError, LogReader, segments
from pbrl.log.recorder import LogWriter
from offline import reward as offline

RUN = "imp-run"
H = 10          # segment length of the label files
EPISODE = 40    # steps per episode
CHUNK = 32      # steps per chunk
CHUNKS = 8      # chunks per actor
ACTORS = ("actor-0", "actor-1")   # actor-0 carries reset seeds (replayable), actor-1 does not


@dataclass
class Truth:
    """The steps written, flattened in the documented index order (actor, seq)."""
    log: Path
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    source: np.ndarray
    episode_id: np.ndarray
    episode_step: np.ndarray
    seed: np.ndarray

    def valid_starts(self) -> np.ndarray:
        n = len(self.reward)
        ok = [s for s in range(n - H + 1)
              if self.source[s] == self.source[s + H - 1]
              and self.episode_id[s] == self.episode_id[s + H - 1]]
        return np.asarray(ok)

    def returns(self, starts) -> np.ndarray:
        return np.array([self.reward[s:s + H].sum() for s in starts])


def _chunk(rng, actor: int, seq: int) -> tuple[S.TrajectoryChunk, dict]:
    t = np.arange(seq * CHUNK, (seq + 1) * CHUNK)
    episode, step = t // EPISODE, t % EPISODE
    obs = rng.standard_normal((CHUNK, 3)).astype(np.float32)
    action = rng.uniform(-1, 1, (CHUNK, 2)).astype(np.float32)
    reward = (obs[:, 0] + 0.5 * action[:, 1]).astype(np.float32)   # the synthetic preference
    seed = (1000 * actor + episode).astype(np.int64)
    c = S.TrajectoryChunk(env_id="Toy-v0", env_index=0)
    for name, value in (("obs", obs), ("action", action), ("env_reward", reward),
                        ("terminated", step == EPISODE - 1), ("truncated", np.zeros(CHUNK, bool)),
                        ("episode_id", episode.astype(np.int64)), ("episode_step", step.astype(np.int64)),
                        ("policy_version", np.zeros(CHUNK, np.int64))):
        S.pack(value, getattr(c, name))
    if actor == 0:
        S.pack(seed, c.reset_seed)
    S.stamp(c.header, RUN, ACTORS[actor], seq, incarnation=11 + actor)
    return c, dict(obs=obs, action=action, reward=reward, episode_id=episode, episode_step=step,
                   seed=seed if actor == 0 else np.full(CHUNK, -1))


def make_log(folder: Path, config: dict | None = None, seed: int = 0) -> Truth:
    """A run folder whose log.mcap holds two actors' chunks, written interleaved in log time (so
    log-time order is not the index order) as the recorder writes them."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    writer = LogWriter(folder / "log.mcap", reserve=None)
    writer.metadata("pbrl.run", {"run_id": RUN, "segment": "0"})
    cfg = config or {"reward_service": {"segment_length": H, "epochs": 40, "ensemble_size": 2}}
    writer.metadata("pbrl.config", {"json": json.dumps(cfg)})
    parts = {a: [] for a in range(len(ACTORS))}
    log_time = 1_000_000
    for seq in range(CHUNKS):
        for actor in reversed(range(len(ACTORS))):     # actor-1 first in log time
            c, arrays = _chunk(rng, actor, seq)
            parts[actor].append(arrays)
            writer.write(f"pbrl/{RUN}/traj/{ACTORS[actor]}", S.TrajectoryChunk, S.encode(c), log_time,
                         c.header.stamp_ns, seq)
            log_time += 1000
    writer.finish()
    flat = {k: np.concatenate([p[k] for a in parts for p in parts[a]]) for k in parts[0][0]}
    source = np.concatenate([np.full(CHUNK * CHUNKS, ACTORS[a]) for a in parts])
    return Truth(folder, flat["obs"], flat["action"], flat["reward"], source, flat["episode_id"],
                 flat["episode_step"], flat["seed"])


@pytest.fixture
def truth(tmp_path) -> Truth:
    return make_log(tmp_path / "run")


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def pairs(truth: Truth, n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random pairs of valid segments, labelled by their true returns (0: first preferred)."""
    rng = np.random.default_rng(seed)
    valid = truth.valid_starts()
    a, b = rng.choice(valid, n), rng.choice(valid, n)
    label = (truth.returns(b) > truth.returns(a)).astype(int)
    return a, b, label


def imported(log: Path) -> tuple[dict, dict, dict]:
    """queries, labels and acks of the log, by query id."""
    q, l, k = {}, {}, {}
    with LogReader(log) as reader:
        for m in reader.messages(["queries/issued", "labels/*", "acks/*"]):
            {"queries": q, "labels": l, "acks": k}[m.topic.split("/")[2]][m.msg.query_id] = m
    return q, l, k


def check_segment(truth: Truth, seg: S.Segment, start: int) -> None:
    sl = slice(start, start + H)
    np.testing.assert_array_equal(S.unpack(seg.obs), truth.obs[sl])
    np.testing.assert_array_equal(S.unpack(seg.action), truth.action[sl])
    np.testing.assert_array_equal(S.unpack(seg.env_reward), truth.reward[sl])
    assert seg.source_id == truth.source[start]
    assert seg.episode_id == truth.episode_id[start]
    assert seg.start_step == truth.episode_step[start]
    assert S.unpack(seg.qpos).shape == (H, 0)          # as the pool fills absent physics state
    if truth.source[start] == "actor-0":               # replayable: seed and the episode's earlier actions
        first = start - int(truth.episode_step[start])
        assert seg.reset_seed == truth.seed[start]
        np.testing.assert_array_equal(S.unpack(seg.prefix_action), truth.action[first:start])
    else:
        assert seg.reset_seed == -1 and len(S.unpack(seg.prefix_action)) == 0


CHOICE = {0: S.Choice.LEFT, 1: S.Choice.RIGHT, -1: S.Choice.EQUAL}


def check_round_trip(truth: Truth, a, b, expected: list[int], annotator: str, before: str) -> None:
    log = truth.log / "log.mcap"
    assert digest(log) == before                               # the original bytes are untouched
    assert [p.name for p in segments(truth.log)] == ["log.mcap", "log.1.mcap"]
    with LogReader(truth.log) as reader:
        assert reader.run_id == RUN
        runs = reader.summary().segment_runs
    assert [r.get("run_id") for r in runs] == [RUN, RUN]
    queries, labels, acks = imported(truth.log)
    assert len(queries) == len(labels) == len(acks) == len(a)
    for n, qid in enumerate(sorted(queries)):
        q, lab = queries[qid].msg, labels[qid]
        assert lab.topic == f"pbrl/{RUN}/labels/{annotator}"
        assert lab.msg.labeler_id == annotator and lab.msg.header.source_id == annotator
        assert lab.msg.teacher == "import"
        assert lab.msg.choice == expected[n]
        assert acks[qid].msg.accepted and acks[qid].msg.labeler_id == annotator
        assert q.env_id == "Toy-v0"
        check_segment(truth, q.left, int(a[n]))
        check_segment(truth, q.right, int(b[n]))
    read = read_labels(str(truth.log))               # what `pbrl offline reward` takes
    assert len(read.choices) == len(a)


def test_a_csv_file_round_trips_into_a_new_segment(truth, tmp_path):
    a, b, label = pairs(truth, 12)
    words = ["left", "right", "equal", "skip", "0", "1", "0.5", "LEFT"]
    codes = {"left": S.Choice.LEFT, "right": S.Choice.RIGHT, "equal": S.Choice.EQUAL,
             "skip": S.Choice.SKIP, "0": S.Choice.LEFT, "1": S.Choice.RIGHT, "0.5": S.Choice.EQUAL}
    choice = [words[i % len(words)] for i in range(len(a))]
    f = tmp_path / "my prefs.csv"
    f.write_text("start_a,start_b,length,choice\n" +
                 "".join(f"{x},{y},{H},{c}\n" for x, y, c in zip(a, b, choice)))
    before = digest(truth.log / "log.mcap")
    out = import_labels(f, truth.log)
    assert out["annotator"] == "import.my_prefs" and out["labels"] == len(a)
    assert out["choices"]["skip"] == choice.count("skip")
    check_round_trip(truth, a, b, [codes[c.lower()] for c in choice], "import.my_prefs", before)


@pytest.mark.parametrize("fmt", ["json", "pickle"])
def test_a_uni_rlhf_file_round_trips(truth, tmp_path, fmt):
    a, b, label = pairs(truth, 15, seed=3)
    label[::5] = -1                                            # Uni-RLHF's "equally good"
    before = digest(truth.log / "log.mcap")
    if fmt == "json":
        f = tmp_path / "hopper_human_labels.json"
        f.write_text(json.dumps({"start_indices": a.tolist(), "start_indices_2": b.tolist(),
                                 "human_label": label.tolist(), "query_length": H}))
    else:   # numpy arrays, the length in the file's name as Uni-RLHF names its files
        f = tmp_path / f"labels_domain_mujoco_env_toy_num_15_len_{H}_x.pkl"
        f.write_bytes(pickle.dumps({"indices_1": a, "indices_2": b, "human_label": label}))
    out = import_labels(f, truth.log, annotator="crowd.alice")
    assert out["segment_length"] == H and out["queries"] == len(a)
    check_round_trip(truth, a, b, [CHOICE[int(v)] for v in label], "crowd.alice", before)


def test_segment_length_from_the_command_line_and_one_hot_rows(truth, tmp_path):
    a, b, label = pairs(truth, 6)
    rows = np.eye(2)[label]
    f = tmp_path / "onehot.pkl"
    f.write_bytes(pickle.dumps({"start_indices": a, "start_indices_2": b, "labels": rows}))
    with pytest.raises(LabelImportError, match="no segment length.*--segment"):
        import_labels(f, truth.log)
    before = digest(truth.log / "log.mcap")
    import_labels(f, truth.log, segment=H)
    check_round_trip(truth, a, b, [CHOICE[int(v)] for v in label], "import.onehot", before)


def test_the_offline_reward_fit_trains_on_the_imported_labels(truth, tmp_path, capsys):
    a, b, label = pairs(truth, 120, seed=5)
    f = tmp_path / "truth.csv"
    f.write_text("start_a,start_b,length,choice\n" +
                 "".join(f"{x},{y},{H},{'right' if c else 'left'}\n" for x, y, c in zip(a, b, label)))
    import_labels(f, truth.log)
    assert offline.main([str(truth.log), "--device", "cpu"]) == 0
    assert "labels: 120" in capsys.readouterr().out
    cfg = offline.service_config(str(truth.log), {}, "cpu")
    result = offline.refit(str(truth.log), cfg)
    assert result.labels == 120
    assert result.env_agreement > 0.7                 # r̂ follows the reward the labels came from
    model = result.model                               # and orders the labelled pairs as they do
    import torch
    with torch.no_grad():
        def ret(starts):
            obs = np.stack([truth.obs[s:s + H] for s in starts])
            act = np.stack([truth.action[s:s + H] for s in starts])
            return model.predict(obs.reshape(-1, 3), act.reshape(-1, 2))[1].numpy().reshape(len(starts), H).sum(1)
        agree = ((ret(b) > ret(a)).astype(int) == label).mean()
    assert agree > 0.8


def test_reimporting_under_the_same_annotator_is_refused(truth, tmp_path):
    a, b, label = pairs(truth, 3)
    f = tmp_path / "p.csv"
    f.write_text("start_a,start_b,length,choice\n" + "".join(f"{x},{y},{H},left\n" for x, y in zip(a, b)))
    import_labels(f, truth.log)
    with pytest.raises(LabelImportError, match="imported with the annotator 'import.p' before"):
        import_labels(f, truth.log)
    import_labels(f, truth.log, annotator="second")
    assert len(segments(truth.log)) == 3
    assert len(read_labels(str(truth.log)).choices) == 6


def test_labels_of_another_segment_length_than_the_logs_queries_are_refused(truth, tmp_path):
    import_labels(csv_file(tmp_path, f"0,{EPISODE},{H},left\n", name="a.csv"), truth.log)
    with pytest.raises(LabelImportError, match=f"queries of segments of {H} steps and these are of 5"):
        import_labels(csv_file(tmp_path, f"0,{EPISODE},5,left\n", name="b.csv"), truth.log)
    assert len(segments(truth.log)) == 2


def test_main_prints_a_summary_and_refuses_with_status_2(truth, tmp_path, capsys):
    f = tmp_path / "p.csv"
    f.write_text(f"start_a,start_b,length,choice\n0,{EPISODE},,left\n")
    assert main([str(f), "--log", str(truth.log), "--segment", str(H)]) == 0
    assert "imported 1 labels of import.p (1 left)" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main([str(f), "--log", str(truth.log / "nothing.mcap"), "--segment", str(H)])
    assert exc.value.code == 2
    assert "no such file" in capsys.readouterr().err


# ----------------------------------------------------------------- refusals: nothing written


def csv_file(tmp_path, rows: str, name: str = "bad.csv", header: str = "start_a,start_b,length,choice") -> Path:
    f = tmp_path / name
    f.write_text(header + "\n" + rows)
    return f


def json_file(tmp_path, d) -> Path:
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(d) if not isinstance(d, str) else d)
    return f


STEPS = len(ACTORS) * CHUNKS * CHUNK


@pytest.mark.parametrize("make, message", [
    (lambda p: csv_file(p, f"0,{STEPS},{H},left\n"), rf"index {STEPS} is out of range: the log has {STEPS} steps"),
    (lambda p: csv_file(p, f"-1,0,{H},left\n"), "index -1 is out of range"),
    (lambda p: csv_file(p, f"0,{STEPS - 5},{H},left\n"), "crosses the end of the log's steps"),
    (lambda p: csv_file(p, f"0,{EPISODE - 5},{H},left\n"), "crosses an episode boundary.*--drop-crossing"),
    (lambda p: csv_file(p, f"0,{CHUNK * CHUNKS - 5},{H},left\n"), "crosses an episode boundary"),  # into actor-1
    (lambda p: csv_file(p, f"0,40,{H},maybe\n"), "line 2: unknown choice 'maybe'"),
    (lambda p: csv_file(p, f"0,40,{H},2\n"), "unknown choice 2"),
    (lambda p: csv_file(p, f"0,40,{H},left\n0,40,{H + 1},left\n"), "several segment lengths"),
    (lambda p: csv_file(p, f"0,40,{H}\n"), "line 2: 3 fields"),
    (lambda p: csv_file(p, f"a,40,{H},left\n"), "must be whole numbers"),
    (lambda p: csv_file(p, "0,40,10,left\n", header="a,b,c,d"), "starts with the header start_a,start_b,length,choice"),
    (lambda p: csv_file(p, ""), "no pairs"),
    (lambda p: json_file(p, {"start_indices": [0, 40], "start_indices_2": [80], "human_label": [0, 1],
                             "query_length": H}), "disagree on the number of pairs: 2 first starts, 1 second"),
    (lambda p: json_file(p, {"start_indices": [0], "start_indices_2": [80], "human_label": [3],
                             "query_length": H}), "label 0: unknown choice 3"),
    (lambda p: json_file(p, {"start_indices": [0], "start_indices_2": [80], "human_label": [[0.3, 0.7]],
                             "query_length": H}), r"label 0 is \[0.3, 0.7\]: unknown choice"),
    (lambda p: json_file(p, {"start_indices": [0.5], "start_indices_2": [80], "human_label": [0],
                             "query_length": H}), "not whole numbers"),
    (lambda p: json_file(p, {"start_indices_2": [80], "human_label": [0], "query_length": H}),
     "no first segments' start indices: expected one of the keys start_indices"),
    (lambda p: json_file(p, {"start_indices": [0], "start_indices_2": [80], "human_label": [0],
                             "query_length": 0}), "at least 1"),
    (lambda p: json_file(p, '{"start_indices": [0,'), "not valid JSON"),
    (lambda p: json_file(p, [1, 2]), "expected an object"),
])
def test_a_file_that_cannot_be_imported_is_refused_and_nothing_is_written(truth, tmp_path, make, message):
    f = make(tmp_path)
    before = digest(truth.log / "log.mcap")
    with pytest.raises(LabelImportError, match=message):
        import_labels(f, truth.log)
    assert [p.name for p in segments(truth.log)] == ["log.mcap"]
    assert sorted(p.name for p in truth.log.iterdir()) == ["log.mcap"]
    assert digest(truth.log / "log.mcap") == before


def test_a_pickle_holding_anything_but_arrays_is_refused(truth, tmp_path):
    f = tmp_path / "evil.pkl"
    f.write_bytes(pickle.dumps({"start_indices": [0], "start_indices_2": [80], "human_label": [0],
                                "when": date(2024, 1, 1)}))
    with pytest.raises(LabelImportError, match="refusing to unpickle datetime.date"):
        import_labels(f, truth.log, segment=H)
    (tmp_path / "junk.pkl").write_bytes(b"\x80\x04junk")
    with pytest.raises(LabelImportError, match="not a readable pickle"):
        import_labels(tmp_path / "junk.pkl", truth.log, segment=H)
    assert [p.name for p in segments(truth.log)] == ["log.mcap"]


def test_drop_crossing_leaves_out_the_pairs_that_cross_an_episode(truth, tmp_path):
    f = csv_file(tmp_path, f"0,{EPISODE - 5},{H},left\n0,{EPISODE},{H},right\n")
    out = import_labels(f, truth.log, drop_crossing=True)
    assert out["labels"] == 1 and out["dropped_crossing"] == 1
    queries, labels, _ = imported(truth.log)
    (q,) = [m.msg for m in queries.values()]
    check_segment(truth, q.right, EPISODE)
    # out of range is never dropped, only refused
    g = csv_file(tmp_path, f"0,{STEPS},{H},left\n", name="g.csv")
    with pytest.raises(LabelImportError, match="out of range"):
        import_labels(g, truth.log, drop_crossing=True)


def test_a_log_that_is_not_a_pbrl_log_is_refused(tmp_path):
    f = csv_file(tmp_path, f"0,40,{H},left\n")
    (tmp_path / "notes.mcap").write_text("hello")
    with pytest.raises(LogError, match="is not an MCAP file"):
        import_labels(f, tmp_path / "notes.mcap")
    other = tmp_path / "other.mcap"                 # an MCAP file, not of a pbrl run
    writer = LogWriter(other, reserve=None)
    writer.write("/camera/info", None, b"raw", 1, 1, 0)
    writer.finish()
    with pytest.raises(LogError, match="not a pbrl log"):
        import_labels(f, other)
    empty = tmp_path / "empty"                      # a pbrl log without steps
    empty.mkdir()
    writer = LogWriter(empty / "log.mcap", reserve=None)
    writer.metadata("pbrl.run", {"run_id": RUN})
    writer.finish()
    with pytest.raises(LogError, match=r"no trajectory chunks \(traj/\*\)"):
        import_labels(f, empty)
    assert sorted(p.name for p in empty.iterdir()) == ["log.mcap"]
    with pytest.raises(LabelImportError, match="--annotator"):
        import_labels(f, empty, annotator="a/b")


def test_csv_indices_name_the_flattened_steps_of_an_imported_minari_data_set(tmp_path):
    """The two imports agree on what an index is: step i of a Minari data set imported by
    pbrl offline import minari is the data set's flattened transition i (read here with h5py)."""
    h5py = pytest.importorskip("h5py")
    from test_import_minari import _make_dataset

    from offline.import_labels import import_labels
    from offline.import_minari import import_minari
    from pbrl.log.reader import LogReader

    dataset = _make_dataset(tmp_path / "datasets")
    log = tmp_path / "log.mcap"
    import_minari(dataset, log)
    with h5py.File(dataset / "data" / "main_data.hdf5", "r") as f:
        episodes = [f[f"episode_{i}"] for i in range(len(f))]
        obs = np.concatenate([np.asarray(g["observations"])[:-1] for g in episodes])
        actions = np.concatenate([np.asarray(g["actions"]) for g in episodes])
        starts = np.cumsum([0] + [len(g["actions"]) for g in episodes])
    # a segment of 5 inside the first and the third episode
    a, b = int(starts[0]) + 3, int(starts[2]) + 1
    (tmp_path / "labels.csv").write_text(f"start_a,start_b,length,choice\n{a},{b},5,right\n")
    import_labels(tmp_path / "labels.csv", log, annotator="alice")
    with LogReader(log) as reader:
        [query] = [m.msg for m in reader.messages(["queries/issued"])]
        [label] = [m.msg for m in reader.messages(["labels/*"])]
    assert label.labeler_id == "alice" and label.choice == S.Choice.RIGHT
    for seg, start in ((query.left, a), (query.right, b)):
        np.testing.assert_allclose(S.unpack(seg.obs), obs[start:start + 5], rtol=1e-6)
        np.testing.assert_allclose(S.unpack(seg.action), actions[start:start + 5], rtol=1e-6)


# ----------------------------------------------------------------- pbrl offline label


def index_of(truth: Truth, seg: S.Segment) -> int:
    """The flattened index of a segment's first step, found from its episode and step."""
    at = np.flatnonzero((truth.source == seg.source_id) & (truth.episode_id == seg.episode_id)
                        & (truth.episode_step == seg.start_step))
    assert len(at) == 1
    return int(at[0])


def test_a_scripted_teacher_labels_random_pairs_of_the_logs_segments(truth):
    from labeler.config import LabelerConfig
    from offline.label import label_log

    before = digest(truth.log / "log.mcap")
    out = label_log(str(truth.log), LabelerConfig(teacher="oracle"), pairs=30, segment=H, seed=3)
    assert out["labels"] == 30 and out["annotator"] == "offline.oracle"
    assert digest(truth.log / "log.mcap") == before
    queries, labels, acks = imported(truth.log)
    assert len(queries) == len(labels) == len(acks) == 30
    valid = set(truth.valid_starts().tolist())
    starts = []
    for qid, m in queries.items():
        q, lab = m.msg, labels[qid].msg
        a, b = index_of(truth, q.left), index_of(truth, q.right)
        assert a in valid and b in valid and a != b          # inside one episode, never itself
        check_segment(truth, q.left, a)
        check_segment(truth, q.right, b)
        ra, rb = truth.reward[a:a + H].astype(np.float64).sum(), truth.reward[b:b + H].astype(np.float64).sum()
        assert lab.choice == (S.Choice.LEFT if ra > rb else S.Choice.RIGHT)
        assert lab.teacher == "oracle" and labels[qid].topic == f"pbrl/{RUN}/labels/offline.oracle"
        assert acks[qid].msg.accepted
        starts += [a, b]
    assert len(set(starts)) > 40                               # drawn across the log, not a few
    assert len(read_labels(str(truth.log)).choices) == 30


def test_offline_label_refuses_a_second_run_under_one_annotator_and_too_long_segments(truth, capsys):
    from offline.label import main as label_main

    assert label_main([str(truth.log), "--pairs", "5", "--segment", str(H)]) == 0
    assert "labeled 5 pairs of 10-step segments" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        label_main([str(truth.log), "--pairs", "5", "--segment", str(H)])
    assert exc.value.code == 2
    assert "already has queries offline.oracle-0000000" in capsys.readouterr().err
    assert label_main([str(truth.log), "--pairs", "5", "--segment", str(H), "--teacher", "mistake",
                       "--eps", "0.5", "--annotator", "noisy"]) == 0
    assert len(imported(truth.log)[1]) == 10
    with pytest.raises(SystemExit):
        label_main([str(truth.log), "--pairs", "5", "--segment", str(EPISODE + 1), "--annotator", "x"])
    assert "0 segments of 41 steps lie inside one episode (its longest episode has 40 steps)" in \
        capsys.readouterr().err
