"""A scripted teacher's answers to a logged run's queries: the labeler's half of the what-if on
label noise (``pbrl offline reward FILE --teacher mistake --eps 0.2``), without rerunning the
environment."""

from __future__ import annotations

from labeler.config import LabelerConfig
from labeler.teachers import Teacher
from pbrl.logfile import LogReader


def relabel_log(log_path: str, teacher: LabelerConfig) -> dict[str, int]:
    """The Choice ``teacher`` makes for every query the log's run issued (queries/issued), by
    query id in the order they were issued."""
    judge = Teacher(teacher)
    choices: dict[str, int] = {}
    try:
        with LogReader(log_path) as log:
            for m in log.messages(["queries/issued"]):
                choices[m.msg.query_id] = judge.label(m.msg)
    finally:
        judge.close()
    return choices
