"""Import a preference label file into an existing pbrl log: ``pbrl offline import labels FILE
--log LOG``.

The file names pairs of segments by the index of their first step into the log's steps, and an
answer per pair. The import writes what a live run would have logged for them, as a NEW segment of
the log (``log.N.mcap``, same run id; the earlier segments' bytes are never touched):

* ``queries/issued``: one PreferenceQuery per pair (query id ``<annotator>-<n>``, acquisition
  ``import``), its segments cut from the logged chunks as the reward service's pool cuts them
  (the same fields and defaults for absent physics state, both read by pbrl.bus.chunks, the reset
  seed and the actions before the segment where the env is re-simulated rather than rendered from
  qpos);
* ``labels/<annotator>``: one Label per pair (labeler id and header source = the annotator,
  teacher ``import``);
* ``acks/<annotator>``: the LabelAck a service sends for an accepted label.

``pbrl offline reward LOG`` and ``pbrl offline policy LOG`` then train on them unchanged.

The index order. Step ``i`` of a log is the ``i``-th step of the concatenation of every logged
``traj/*`` chunk, ordered by (actor id = header.source_id, env_index, incarnation in the order
the log first shows it, header.seq), each chunk's steps in their own order. For an imported data
set (one actor, one environment, chunks numbered in episode order) that is the data set's
episodes flattened in order, the index into its flattened transitions; a message two segments of
the log hold is counted once (LogReader reads it once).

A segment is ``length`` consecutive steps of ONE episode: Uni-RLHF's segments may run across an
episode boundary of the flattened data set, pbrl's never do (a Segment has one episode id and
start step, and a labeler renders or replays it as one). A pair whose segment crosses an episode
end (or leaves the log's steps) is refused, naming the pair; with ``--drop-crossing`` the pairs
that cross an episode boundary are left out instead (counted in the summary). Segments are never
padded.

Formats (``--format auto`` picks by suffix, else by content):

* Uni-RLHF's (JSON object or pickle of a dict of arrays): the first segments' starts under
  ``start_indices`` / ``start_indices_1`` / ``indices_1`` / ``indices``, the second's under
  ``start_indices_2`` / ``indices_2``, the answers under ``human_label`` / ``human_labels`` /
  ``label`` / ``labels``: 0 (segment 1 preferred), 1 (segment 2), -1 or 0.5 (equally good); or
  rows of two (``[1, 0]``, ``[0, 1]``, ``[0.5, 0.5]``). The segment length under
  ``segment_length`` / ``query_length`` / ``len_query`` / ``length``, else ``_len_<N>`` in the
  file's name (Uni-RLHF's file naming), else ``--segment N``.
* CSV with the header ``start_a,start_b,length,choice``: choice ``left``/``right``/``equal``/
  ``skip`` or Uni-RLHF's numbers ``0``/``1``/``0.5`` (``-1``: equal); ``length`` may be empty
  where ``--segment`` gives it; all pairs have one length.

Pickle files are unpickled with a loader that accepts only plain containers and numpy arrays, but
unpickling is still only for files you trust: name only files you made or got from a source you
trust.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import os
import pickle
import re
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pbrl.log.reader import LogError, LogReader, next_segment
from pbrl.log.recorder import LogWriter
from pbrl.bus.chunks import SEGMENT_FIELDS, read_chunk
from pbrl.bus.schema import (
    Choice, Label, LabelAck, MessageError, PreferenceQuery, Segment, encode, new_incarnation, pack,
    stamp, unpack,
)
from pbrl.bus import topics as T
from pbrl.bus.topics import ROOT, check_name
from pbrl.bus.validate import MAX_ID_CHARS

TEACHER = "import"
ACQUISITION = "import"
SERVICE_SOURCE = "import"  # the header source of the acks (a live run: the reward service)

FIRST_KEYS = ("start_indices", "start_indices_1", "indices_1", "indices")
SECOND_KEYS = ("start_indices_2", "indices_2")
LABEL_KEYS = ("human_label", "human_labels", "label", "labels")
LENGTH_KEYS = ("segment_length", "query_length", "len_query", "length")
CSV_HEADER = ["start_a", "start_b", "length", "choice"]
WORDS = {"left": Choice.LEFT, "right": Choice.RIGHT, "equal": Choice.EQUAL, "skip": Choice.SKIP}
CHOICE_NAMES = {v: k for k, v in WORDS.items()}


class LabelImportError(ValueError):
    """A label file that cannot be imported; the text says what is wrong and what to do."""




@dataclass
class Pairs:
    first: np.ndarray    # [n] int64 start index of segment 1 (left, σ⁰)
    second: np.ndarray   # [n] int64 start index of segment 2 (right, σ¹)
    choice: list[int]    # [n] Choice
    length: int


# ----------------------------------------------------------------- reading label files


class _Refused(pickle.UnpicklingError):
    pass


class _ArraysOnly(pickle.Unpickler):
    """Unpickles plain containers and numpy arrays; any other class is refused."""

    _NUMPY = {"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"}

    def find_class(self, module: str, name: str):
        if module.split(".")[0] == "numpy" and name in self._NUMPY:
            return super().find_class(module, name)
        if module in ("collections",) and name == "OrderedDict":
            return super().find_class(module, name)
        raise _Refused(f"refusing to unpickle {module}.{name}: only dicts, lists and "
                                     "numpy arrays are loaded from a label file")


def _detect(path: Path, data: bytes) -> str:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix == ".json":
        return "json"
    if suffix in (".pkl", ".pickle", ".p"):
        return "pickle"
    if data[:1] == b"\x80":
        return "pickle"
    if data.lstrip()[:1] in (b"{", b"["):
        return "json"
    return "csv"


def _pick(d: dict, keys: tuple[str, ...], what: str, path: Path, required: bool = True):
    found = [k for k in keys if k in d]
    if len(found) > 1:
        raise LabelImportError(f"{path}: holds {what} under several keys ({', '.join(found)}); keep one")
    if not found:
        if required:
            raise LabelImportError(f"{path}: no {what}: expected one of the keys {', '.join(keys)} "
                               f"(the file has {', '.join(map(str, d)) or 'none'})")
        return None
    return d[found[0]]


def _indices(values, key: str, path: Path) -> np.ndarray:
    try:
        a = np.asarray(values)
    except Exception as exc:  # ragged lists and such
        raise LabelImportError(f"{path}: {key} is not an array of indices ({exc})") from None
    a = a.reshape(-1) if a.ndim == 2 and 1 in a.shape else a
    if a.ndim != 1:
        raise LabelImportError(f"{path}: {key} must be a flat array of step indices, not of shape {list(a.shape)}")
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise LabelImportError(f"{path}: {key} holds indices that are not whole numbers")
        a = a.astype(np.int64)
    elif a.dtype.kind not in "iu" and len(a):
        raise LabelImportError(f"{path}: {key} must hold integer step indices, not {a.dtype}")
    return a.astype(np.int64)


def _number_choice(v: float, where: str) -> int:
    if v == 0:
        return Choice.LEFT
    if v == 1:
        return Choice.RIGHT
    if v in (0.5, -1):
        return Choice.EQUAL
    raise LabelImportError(f"{where}: unknown choice {v!r}: use 0 (the first segment preferred), 1 (the "
                       "second), 0.5 or -1 (equally good)")


def _choices(values, path: Path) -> list[int]:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise LabelImportError(f"{path}: the labels must be numbers (0, 1, 0.5 or -1, or rows like "
                           "[1, 0]), not a mix of other values") from None
    if a.ndim == 2 and a.shape[1] == 2:   # one row of two per pair: [1, 0], [0, 1], [0.5, 0.5]
        rows = {(1.0, 0.0): Choice.LEFT, (0.0, 1.0): Choice.RIGHT, (0.5, 0.5): Choice.EQUAL}
        out = []
        for i, row in enumerate(a):
            c = rows.get((float(row[0]), float(row[1])))
            if c is None:
                raise LabelImportError(f"{path}: label {i} is {row.tolist()}: unknown choice; rows must be "
                                   "[1, 0] (segment 1 preferred), [0, 1] or [0.5, 0.5]")
            out.append(c)
        return out
    a = a.reshape(-1) if a.ndim == 2 and a.shape[1] == 1 else a
    if a.ndim != 1:
        raise LabelImportError(f"{path}: the labels must be a flat array (or rows of two), not of shape {list(a.shape)}")
    return [_number_choice(float(v), f"{path}: label {i}") for i, v in enumerate(a)]


def _length_from(value, path: Path) -> int | None:
    if value is None:
        return None
    a = np.asarray(value)
    if a.size == 0:
        return None
    if a.size > 1:
        if not np.all(a == a.reshape(-1)[0]):
            raise LabelImportError(f"{path}: the segment lengths differ between pairs; pbrl's queries of one "
                               "import have one length")
        a = a.reshape(-1)[0]
    try:
        f = float(a)
    except (TypeError, ValueError):
        raise LabelImportError(f"{path}: the segment length {value!r} is not a number") from None
    if f != int(f):
        raise LabelImportError(f"{path}: the segment length {value!r} is not a whole number")
    return int(f)


def _from_arrays(d, path: Path, segment: int | None) -> Pairs:
    if not isinstance(d, dict):
        raise LabelImportError(f"{path}: expected an object (dict) of arrays, got a {type(d).__name__}")
    first = _indices(_pick(d, FIRST_KEYS, "first segments' start indices", path), "start_indices", path)
    second = _indices(_pick(d, SECOND_KEYS, "second segments' start indices", path), "start_indices_2", path)
    choice = _choices(_pick(d, LABEL_KEYS, "labels", path), path)
    if not (len(first) == len(second) == len(choice)):
        raise LabelImportError(f"{path}: the arrays disagree on the number of pairs: {len(first)} first "
                           f"starts, {len(second)} second starts, {len(choice)} labels")
    length = _length_from(_pick(d, LENGTH_KEYS, "segment length", path, required=False), path)
    if length is None:
        named = re.search(r"_len_(\d+)", path.name)
        length = int(named[1]) if named else None
    return Pairs(first, second, choice, _checked_length(length, segment, path))


def _checked_length(length: int | None, segment: int | None, path: Path) -> int:
    if length is not None and segment is not None and length != segment:
        raise LabelImportError(f"{path}: the file's segment length is {length}, --segment says {segment}; "
                           "leave --segment out or make them agree")
    length = length if length is not None else segment
    if length is None:
        raise LabelImportError(f"{path}: no segment length: the file gives none; pass --segment N")
    if length < 1:
        raise LabelImportError(f"{path}: the segment length must be at least 1, not {length}")
    return length


def _from_csv(text: str, path: Path, segment: int | None) -> Pairs:
    rows = list(csv.reader(io.StringIO(text)))
    rows = [r for r in rows if any(cell.strip() for cell in r)]
    if not rows or [c.strip().lower() for c in rows[0]] != CSV_HEADER:
        got = ",".join(rows[0]) if rows else "an empty file"
        raise LabelImportError(f"{path}: a label CSV starts with the header {','.join(CSV_HEADER)}, not {got[:120]!r}")
    first, second, choice, lengths = [], [], [], set()
    for line, row in enumerate(rows[1:], start=2):
        where = f"{path}, line {line}"
        if len(row) != 4:
            raise LabelImportError(f"{where}: {len(row)} fields; a row has 4 ({','.join(CSV_HEADER)})")
        a, b, n, c = (cell.strip() for cell in row)
        try:
            first.append(int(a))
            second.append(int(b))
            if n:
                lengths.add(int(n))
        except ValueError:
            raise LabelImportError(f"{where}: start_a, start_b and length must be whole numbers, not "
                               f"{a!r}, {b!r}, {n!r}") from None
        word = c.lower()
        if word in WORDS:
            choice.append(WORDS[word])
        else:
            try:
                value = float(word)
            except ValueError:
                raise LabelImportError(f"{where}: unknown choice {c!r}: use left, right, equal, skip, or "
                                   "0 (a preferred), 1 (b), 0.5 (equal)") from None
            choice.append(_number_choice(value, where))
    if not first:
        raise LabelImportError(f"{path}: the header is all there is: no pairs to import")
    if len(lengths) > 1:
        raise LabelImportError(f"{path}: the rows give several segment lengths ({sorted(lengths)}); the "
                           "queries of one import have one length")
    length = _checked_length(next(iter(lengths)) if lengths else None, segment, path)
    return Pairs(np.asarray(first, np.int64), np.asarray(second, np.int64), choice, length)


def read_pairs(path: str | Path, segment: int | None = None, fmt: str = "auto") -> Pairs:
    """The pairs and answers of a label file (see the module's docstring for the formats)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LabelImportError(f"{path}: cannot read the label file ({exc.strerror})") from None
    fmt = _detect(path, data) if fmt == "auto" else fmt
    if fmt == "csv":
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise LabelImportError(f"{path}: not a UTF-8 CSV file (for a pickle pass --format pickle)") from None
        pairs = _from_csv(text, path, segment)
    elif fmt == "json":
        try:
            d = json.loads(data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise LabelImportError(f"{path}: not valid JSON ({exc})") from None
        pairs = _from_arrays(d, path, segment)
    elif fmt == "pickle":
        try:
            d = _ArraysOnly(io.BytesIO(data)).load()
        except _Refused as exc:
            raise LabelImportError(f"{path}: {exc}") from None
        except Exception as exc:
            raise LabelImportError(f"{path}: not a readable pickle file ({type(exc).__name__}: {exc})") from None
        pairs = _from_arrays(d, path, segment)
    else:
        raise LabelImportError(f"unknown format {fmt!r}: use auto, json, pickle or csv")
    if not len(pairs.first):
        raise LabelImportError(f"{path}: no pairs to import")
    return pairs


# ----------------------------------------------------------------- the log's steps


@dataclass
class LogSteps:
    """Every logged step in the import's index order (see the module's docstring)."""

    run_id: str
    env_id: list[str]               # per chunk
    chunk_start: np.ndarray         # [C] index of each chunk's first step
    stream: np.ndarray              # [S] (source, env_index, incarnation) number of the step's chunk
    episode_id: np.ndarray          # [S]
    episode_step: np.ndarray        # [S]
    done: np.ndarray                # [S] terminated | truncated
    seed: np.ndarray                # [S] reset seed where the step's chunk is re-simulated, else -1
    replayable: np.ndarray          # [S] bool: the chunk carries reset seeds and no physics state
    arrays: dict[str, np.ndarray]   # field -> [S, ...]
    sources: list[tuple[str, int]]  # per stream: (source id, env index)
    end_ns: int

    def __len__(self) -> int:
        return len(self.episode_id)


def _order_key(chunks: list) -> list:
    """The chunks in the index order: (source, env_index, incarnation as first seen, seq)."""
    seen: dict[tuple[str, int], int] = {}
    for m in chunks:
        h = m.msg.header
        seen.setdefault((h.source_id, h.incarnation), len(seen))
    return sorted(chunks, key=lambda m: (m.msg.header.source_id, int(m.msg.env_index),
                                         seen[(m.msg.header.source_id, m.msg.header.incarnation)],
                                         m.msg.header.seq))


def read_steps(log_path: str | Path) -> LogSteps:
    """The log's steps in the import's order; a log that is not a pbrl log is refused."""
    with LogReader(log_path) as log:
        run_id = log.run_id
        summary = log.summary()
        chunks = list(log.messages([T.TRAJ_ALL]))
    of_a_run = (any(t.topic.startswith(f"{ROOT}/{run_id}/") for t in summary.topics)
                or any(r.get("run_id") for r in summary.segment_runs))
    if not run_id or not of_a_run:
        raise LogError(f"{log_path} is not a pbrl log: it has no run id (no pbrl.run metadata, no "
                       f"{ROOT}/<run>/... topics); import labels into a log made by pbrl (a run's log, "
                       "or `pbrl offline import minari`)")
    chunks = [m for m in chunks if m.msg is not None]
    if not chunks:
        raise LogError(f"{log_path} has no trajectory chunks (traj/*): there are no steps for the "
                       "labels' indices to name; import a data set first (`pbrl offline import minari`)")
    chunks = _order_key(chunks)
    per_field: dict[str, list[np.ndarray]] = {f: [] for f in SEGMENT_FIELDS}
    meta = {k: [] for k in ("stream", "episode_id", "episode_step", "done", "seed", "replayable")}
    streams: dict[tuple[str, int, int], int] = {}
    starts, env_ids, at = [], [], 0
    for m in chunks:
        c, h = m.msg, m.msg.header
        read = read_chunk(c, m.topic)
        try:
            arrays = read.segment_arrays()
            seeds = read.replay_seeds()
        except MessageError as exc:
            raise LogError(f"{log_path}: chunk {h.seq} of {h.source_id} cannot be read: {exc.problem}") from None
        eid, est, done = read.episode_id, read.episode_step, read.done
        key = (h.source_id, int(c.env_index), int(h.incarnation))
        sid = streams.setdefault(key, len(streams))
        for f in SEGMENT_FIELDS:
            per_field[f].append(arrays[f])
        meta["stream"].append(np.full(read.steps, sid, np.int64))
        meta["episode_id"].append(eid.astype(np.int64))
        meta["episode_step"].append(est.astype(np.int64))
        meta["done"].append(done.astype(bool))
        meta["seed"].append(np.full(read.steps, -1, np.int64) if seeds is None else seeds.astype(np.int64))
        meta["replayable"].append(np.full(read.steps, seeds is not None))
        starts.append(at)
        env_ids.append(c.env_id)
        at += read.steps
    joined = {}
    for f, parts in per_field.items():
        shapes = {p.shape[1:] for p in parts}
        if len(shapes) > 1:
            raise LogError(f"{log_path}: the chunks' {f} arrays have different per-step shapes "
                           f"({sorted(map(list, shapes))}): the log holds more than one environment")
        joined[f] = np.concatenate(parts)
    return LogSteps(run_id=run_id, env_id=env_ids, chunk_start=np.asarray(starts, np.int64),
                    **{k: np.concatenate(v) for k, v in meta.items()}, arrays=joined,
                    sources=[(s, e) for s, e, _ in streams], end_ns=summary.end_ns)


def _problem(steps: LogSteps, start: int, H: int) -> str:
    """Why [start, start + H) is not one segment of the log, or ''."""
    S = len(steps)
    if start < 0 or start >= S:
        return f"index {start} is out of range: the log has {S} steps (0..{S - 1})"
    if start + H > S:
        return (f"the segment {start}..{start + H - 1} crosses the end of the log's steps "
                f"(the last is {S - 1})")
    sl = slice(start, start + H)
    same = ((steps.stream[sl] == steps.stream[start]).all()
            and (steps.episode_id[sl] == steps.episode_id[start]).all()
            and (steps.episode_step[sl] == steps.episode_step[start] + np.arange(H)).all()
            and not steps.done[start:start + H - 1].any())
    if not same:
        return (f"the segment {start}..{start + H - 1} crosses an episode boundary (pbrl's segments "
                "are steps of one episode)")
    return ""


EPISODE = "episode boundary"


def segment_at(steps: LogSteps, start: int, H: int) -> Segment:
    """The Segment of steps [start, start + H), as the pool makes one (pool.SegmentPool.segment)."""
    source, env_index = steps.sources[int(steps.stream[start])]
    first = int(steps.episode_step[start])
    seg = Segment(source_id=source, env_index=env_index, episode_id=int(steps.episode_id[start]),
                  start_step=first, reset_seed=-1)
    for f in SEGMENT_FIELDS:
        pack(steps.arrays[f][start:start + H], getattr(seg, f))
    if steps.replayable[start] and steps.seed[start] >= 0:
        # the episode's actions from step 0 are in the log right before: the segment can be replayed
        zero = start - first
        if zero >= 0 and _problem(steps, zero, first + 1) == "":
            seg.reset_seed = int(steps.seed[start])
            pack(steps.arrays["action"][zero:start], seg.prefix_action)
    return seg


# ----------------------------------------------------------------- the import


def check_annotator(annotator: str) -> str:
    """An annotator id that can name a labels/<id> topic, and <id>-NNNNNNN query ids within the
    ids' length limit; LabelImportError otherwise."""
    try:
        check_name("annotator", annotator)
    except ValueError as exc:
        raise LabelImportError(f"--annotator: {exc}") from None
    if len(annotator) > MAX_ID_CHARS - 8:
        raise LabelImportError(f"--annotator has at most {MAX_ID_CHARS - 8} characters, not {len(annotator)}")
    return annotator


def default_annotator(file: str | Path) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(file).stem).strip("._") or "labels"
    return f"import.{stem}"[:64]


def _existing_queries(log_path) -> tuple[set[str], set[int]]:
    """The query ids the log holds, and the lengths of their segments."""
    ids, lengths = set(), set()
    with LogReader(log_path) as log:
        for m in log.messages([T.QUERIES_ISSUED]):
            if m.msg is not None:
                ids.add(m.msg.query_id)
                lengths.add(len(unpack(m.msg.left.env_reward, "env_reward")))
    return ids, lengths


def import_labels(file: str | Path, log: str | Path, annotator: str | None = None,
                  segment: int | None = None, fmt: str = "auto",
                  drop_crossing: bool = False) -> dict:
    """Import the label file ``file`` into the log at ``log`` as a new segment; returns a summary.
    Raises LogError or LabelImportError (nothing written) for what cannot be imported."""
    annotator = check_annotator(annotator or default_annotator(file))
    pairs = read_pairs(file, segment, fmt)
    steps = read_steps(log)
    H = pairs.length
    keep, dropped, problems = [], 0, []
    for i, (a, b) in enumerate(zip(pairs.first.tolist(), pairs.second.tolist())):
        why = [w for w in (_problem(steps, a, H), _problem(steps, b, H)) if w]
        if not why:
            keep.append(i)
        elif drop_crossing and all(EPISODE in w for w in why):
            dropped += 1
        else:
            problems.append(f"pair {i} ({a}, {b}): {'; '.join(why)}")
    if problems:
        hint = ("; segments run from their start index for the segment length, within one episode: "
                "check that the file was made for this log (its steps in the order of "
                "`pbrl offline import minari`) and the segment length")
        if any(EPISODE in p for p in problems) and not drop_crossing:
            hint += "; --drop-crossing leaves out the pairs that cross an episode boundary"
        raise LabelImportError(f"{file}: {len(problems)} of {len(pairs.first)} pairs do not name segments of "
                           f"{log}: " + "; ".join(problems[:5]) + (" ..." if len(problems) > 5 else "") + hint)
    if not keep:
        raise LabelImportError(f"{file}: every pair crosses an episode boundary: nothing to import")
    env_id = env_of(steps, [int(s) for i in keep for s in (pairs.first[i], pairs.second[i])], file)
    queries = [query_at(steps, f"{annotator}-{n:07d}", int(pairs.first[i]), int(pairs.second[i]), H,
                        env_id, ACQUISITION) for n, i in enumerate(keep)]
    choices = [int(pairs.choice[i]) for i in keep]
    digest = hashlib.sha256(Path(file).read_bytes()).hexdigest()
    path = write_labeled_queries(log, steps, queries, choices, annotator, TEACHER, {
        "kind": "labels", "file": str(file), "sha256": digest, "annotator": annotator,
        "pairs": len(keep), "segment_length": H, "dropped_crossing": dropped},
        "pbrl offline import labels", again="this file was imported")
    return {"segment": str(path), "run_id": steps.run_id, "annotator": annotator,
            "queries": len(keep), "labels": len(keep), "dropped_crossing": dropped,
            "segment_length": H, "steps": len(steps), "choices": choice_counts(choices), "env_id": env_id}


def env_of(steps: LogSteps, starts: list[int], what) -> str:
    """The one env id of the chunks holding ``starts``; several are refused."""
    env_ids = {steps.env_id[int(np.searchsorted(steps.chunk_start, s, side="right")) - 1] for s in starts}
    if len(env_ids) > 1:
        raise LabelImportError(f"{what}: the pairs' segments come from several environments ({sorted(env_ids)})")
    return env_ids.pop()


def query_at(steps: LogSteps, query_id: str, first: int, second: int, H: int, env_id: str,
             acquisition: str) -> PreferenceQuery:
    """The query of the segments [first, first + H) and [second, second + H) of the log's steps."""
    query = PreferenceQuery(query_id=query_id, model_version=0, acquisition=acquisition, score=0.0,
                            env_id=env_id)
    query.left.CopyFrom(segment_at(steps, first, H))
    query.right.CopyFrom(segment_at(steps, second, H))
    return query


def choice_counts(choices: list[int]) -> dict[str, int]:
    counts = {name: 0 for name in WORDS}
    for c in choices:
        counts[CHOICE_NAMES[c]] += 1
    return counts


def write_labeled_queries(log: str | Path, steps: LogSteps, queries: list[PreferenceQuery],
                          choices: list[int], annotator: str, teacher: str, about: dict,
                          recorder: str, again: str) -> Path:
    """Write ``queries`` with their answers ``choices`` as what a live run logs for them
    (queries/issued, labels/<annotator> with the annotator as source, accepted acks) into a new
    segment of the log, under a temporary name renamed into place; returns the segment's path.
    ``about`` goes into the segment's pbrl.import metadata; ``again`` says, in a refusal, what
    already wrote these query ids."""
    H = len(unpack(queries[0].left.env_reward, "env_reward"))
    existing, lengths = _existing_queries(log)
    if lengths - {H}:
        raise LabelImportError(
            f"{log} holds queries of segments of {', '.join(map(str, sorted(lengths)))} steps and these "
            f"are of {H}: `pbrl offline reward` fits one segment length; label "
            f"{min(lengths)}-step segments in this log, or these in a log without queries")
    taken = existing & {q.query_id for q in queries}
    if taken:
        raise LabelImportError(f"{log} already has queries {sorted(taken)[0]}...: {again} with the "
                               f"annotator {annotator!r} before; pass another --annotator to do it again")
    index, path = next_segment(log)
    tmp = path.with_name(path.name + ".importing")   # not a segment name: readers ignore it
    if tmp.exists():
        tmp.unlink()                                  # what an interrupted import left
    prefix = f"{ROOT}/{steps.run_id}/"
    incarnation = new_incarnation()
    writer = LogWriter(tmp, reserve=None)
    try:
        writer.metadata("pbrl.run", {
            "run_id": steps.run_id, "started_ns": time.time_ns(), "host": socket.gethostname(),
            "recorder": recorder, "segment": index, "incarnation": incarnation,
        })
        writer.metadata("pbrl.import", about)
        log_time = max(time.time_ns(), steps.end_ns + 1)
        for n, (query, choice) in enumerate(zip(queries, choices)):
            label = Label(query_id=query.query_id, labeler_id=annotator, teacher=teacher,
                          choice=choice, model_version=0)
            ack = LabelAck(query_id=query.query_id, labeler_id=annotator, accepted=True, labels_total=n + 1)
            for topic, msg, source in ((T.QUERIES_ISSUED, query, SERVICE_SOURCE),
                                       (T.labels_key(annotator), label, annotator),
                                       (T.acks_key(annotator), ack, SERVICE_SOURCE)):
                stamp(msg.header, steps.run_id, source, n, incarnation)
                writer.write(prefix + topic, type(msg), encode(msg), log_time, msg.header.stamp_ns, n)
                log_time += 1
        writer.finish()
        if path.exists():
            raise LabelImportError(f"{path} appeared while writing: another writer is at this log; "
                                   "run the command again when it is done")
        os.rename(tmp, path)
    except BaseException:
        writer.finish()
        tmp.unlink(missing_ok=True)
        raise
    return path


def main(argv: list[str] | None = None) -> int:
    """``pbrl offline import labels FILE --log LOG``."""
    p = argparse.ArgumentParser(
        prog="pbrl offline import labels",
        description="Import a preference label file (Uni-RLHF's JSON or pickle, or a CSV) into a pbrl "
                    "log as the queries and labels a live run would have logged, in a new segment of "
                    "the log (the existing segments are not touched). Indices name the log's steps: "
                    "all traj/* chunks ordered by (actor id, env index, incarnation, chunk seq), i.e. "
                    "an imported data set's episodes flattened in order.")
    p.add_argument("file", help="the label file: .json / .pkl (Uni-RLHF's keys start_indices, "
                                "start_indices_2, human_label; 0 first preferred, 1 second, -1 or 0.5 "
                                "equal) or .csv (start_a,start_b,length,choice with left|right|equal|"
                                "skip or 0/1/0.5). A pickle is unpickled (dicts, lists and numpy arrays "
                                "only): name only files you trust")
    p.add_argument("--log", required=True, help="the pbrl log: a run folder or its log file")
    p.add_argument("--annotator", help="the labels' labeler id and source (default import.<file stem>)")
    p.add_argument("--segment", type=int, metavar="N",
                   help="the segment length where the file gives none (Uni-RLHF: the _len_N of its name)")
    p.add_argument("--format", default="auto", choices=["auto", "json", "pickle", "csv"])
    p.add_argument("--drop-crossing", action="store_true",
                   help="leave out pairs whose segment crosses an episode boundary (refused otherwise)")
    args = p.parse_args(argv)
    try:
        out = import_labels(args.file, args.log, args.annotator, args.segment, args.format,
                            args.drop_crossing)
    except (LabelImportError, LogError) as exc:
        p.exit(2, f"pbrl offline import labels: {exc}\n")
    choices = ", ".join(f"{v} {k}" for k, v in out["choices"].items() if v)
    dropped = f" ({out['dropped_crossing']} crossing an episode boundary left out)" if out["dropped_crossing"] else ""
    print(f"imported {out['labels']} labels of {out['annotator']} ({choices}), segments of "
          f"{out['segment_length']} steps{dropped}, into {out['segment']} (run {out['run_id']})")
    return 0
