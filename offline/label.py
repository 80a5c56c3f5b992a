"""Scripted teachers on logs, without rerunning the environment.

- :func:`relabel_log`: a teacher's answers to a logged run's queries, the labeler's half of the
  what-if on label noise (``pbrl offline reward FILE --teacher mistake --eps 0.2``).
- ``pbrl offline label LOG --teacher oracle --pairs N --segment 50``: a teacher labels N new pairs
  of segments of the log's steps (a recorded run's, or an imported data set's), drawn uniformly
  from the segments that lie inside one episode. Queries, labels and acks go into a new segment of
  the log as a live run would have logged them, so every offline command reads them.
"""

from __future__ import annotations

import argparse

import numpy as np

from labeler.config import SCRIPTED, LabelerConfig
from labeler.teachers import Teacher
from pbrl.bus import topics as T
from pbrl.config import ConfigError, from_dict
from offline.import_labels import (LabelImportError, LogSteps, check_annotator, choice_counts, env_of, query_at,
                                read_steps, write_labeled_queries)
from pbrl.log.reader import LogError, LogReader

ACQUISITION = "uniform"


def relabel_log(log_path: str, teacher: LabelerConfig) -> dict[str, int]:
    """The Choice ``teacher`` makes for every query the log's run issued (queries/issued), by
    query id in the order they were issued."""
    judge = Teacher(teacher)
    choices: dict[str, int] = {}
    try:
        with LogReader(log_path) as log:
            for m in log.messages([T.QUERIES_ISSUED]):
                choices[m.msg.query_id] = judge.label(m.msg)
    finally:
        judge.close()
    return choices


def segment_starts(steps: LogSteps, H: int) -> np.ndarray:
    """Every index s whose steps [s, s + H) are consecutive steps of one episode."""
    S = len(steps)
    if S < H:
        return np.zeros(0, np.int64)
    s = np.arange(S - H + 1)
    last = s + H - 1
    ends = np.concatenate([[0], np.cumsum(steps.done)])       # dones in [s, s + H - 1): none allowed
    ok = ((steps.stream[last] == steps.stream[s]) & (steps.episode_id[last] == steps.episode_id[s])
          & (steps.episode_step[last] - steps.episode_step[s] == H - 1) & (ends[last] - ends[s] == 0))
    return s[ok]


def label_log(log_path: str, teacher: LabelerConfig, pairs: int, segment: int,
              annotator: str | None = None, seed: int = 0) -> dict:
    """Draw ``pairs`` pairs of ``segment``-step segments of the log, have ``teacher`` answer them
    and write the queries and labels into a new segment of the log; returns a summary."""
    annotator = check_annotator(annotator or f"offline.{teacher.teacher}")
    if pairs < 1 or segment < 1:
        raise LabelImportError(f"--pairs and --segment must be at least 1 (got {pairs} and {segment})")
    steps = read_steps(log_path)
    starts = segment_starts(steps, segment)
    if len(starts) < 2:
        longest = int(steps.episode_step.max()) + 1 if len(steps) else 0
        raise LabelImportError(f"{log_path}: {len(starts)} segments of {segment} steps lie inside one episode "
                               f"(its longest episode has {longest} steps); ask for a shorter --segment")
    if not np.isfinite(steps.arrays["env_reward"]).all():
        raise LabelImportError(f"{log_path}: its steps' rewards are not all finite: a scripted teacher "
                               "judges segments by their rewards")
    rng = np.random.default_rng(seed)
    first = rng.choice(starts, pairs)
    second = rng.choice(starts, pairs)
    same = first == second
    while same.any():                       # a segment is never compared with itself
        second[same] = rng.choice(starts, int(same.sum()))
        same = first == second
    env_id = env_of(steps, np.concatenate([first, second]).tolist(), log_path)
    queries = [query_at(steps, f"{annotator}-{n:07d}", int(a), int(b), segment, env_id, ACQUISITION)
               for n, (a, b) in enumerate(zip(first, second))]
    judge = Teacher(teacher)
    try:
        choices = [judge.label(q) for q in queries]
    finally:
        judge.close()
    path = write_labeled_queries(log_path, steps, queries, choices, annotator, teacher.teacher, {
        "kind": "teacher", "teacher": teacher.teacher, "annotator": annotator, "pairs": pairs,
        "segment_length": segment, "seed": seed}, "pbrl offline label", again="this log was labeled")
    return {"segment": str(path), "run_id": steps.run_id, "annotator": annotator, "labels": pairs,
            "segment_length": segment, "segments": len(starts), "choices": choice_counts(choices),
            "env_id": env_id}


def main(argv: list[str] | None = None) -> int:
    """``pbrl offline label LOG --teacher oracle --pairs N --segment 50``."""
    p = argparse.ArgumentParser(
        prog="pbrl offline label",
        description="Label N random pairs of segments of a log's steps (a run's, or an imported data "
                    "set's) with a scripted teacher, judged by the logged rewards; the queries and "
                    "labels go into a new segment of the log (the existing ones are not touched).")
    p.add_argument("log", help="the pbrl log: a run folder or its log file")
    p.add_argument("--teacher", default="oracle", choices=SCRIPTED)
    p.add_argument("--pairs", type=int, required=True, help="how many pairs to label")
    p.add_argument("--segment", type=int, default=50, help="segment length in steps (default 50)")
    p.add_argument("--seed", type=int, default=0, help="draws the pairs and seeds the teacher")
    p.add_argument("--eps", type=float, help="the mistake teacher's error rate")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="another labeler key of the teacher, e.g. beta=2 or equal_threshold=5")
    p.add_argument("--annotator", help="the labels' labeler id (default offline.<teacher>)")
    args = p.parse_args(argv)
    from pbrl.config import parse_overrides

    values = {**parse_overrides(args.set), "teacher": args.teacher, "seed": args.seed}
    if args.eps is not None:
        values["epsilon"] = args.eps
    try:
        teacher = from_dict(LabelerConfig, values, "labeler")
        out = label_log(args.log, teacher, args.pairs, args.segment, args.annotator, args.seed)
    except (LabelImportError, LogError, ConfigError) as exc:
        p.exit(2, f"pbrl offline label: {exc}\n")
    choices = ", ".join(f"{v} {k}" for k, v in out["choices"].items() if v)
    print(f"labeled {out['labels']} pairs of {out['segment_length']}-step segments (of {out['segments']:,} "
          f"inside one episode) with the {args.teacher} teacher as {out['annotator']} ({choices}), into "
          f"{out['segment']} (run {out['run_id']})")
    return 0
