"""A preference run's queries and labels read back from its log: every issued query, the label
the service accepted for each (the first a labeler sent that the service acked), the last reward
model it published and the run's config. The offline refit and policies train on them;
``pbrl resume`` seeds a reward service's state with them."""

from __future__ import annotations

from dataclasses import dataclass, field

from pbrl.bus import topics as T
from pbrl.bus.schema import Label, LabelAck, PreferenceQuery, RewardModelSnapshot
from pbrl.log.reader import LogError, LogReader
from pbrl.nets.preference_transformer import PreferenceTransformerEnsemble
from pbrl.nets.reward import RewardEnsemble
from pbrl.nets.reward_models import model_from_snapshot


@dataclass
class LoggedLabels:
    queries: dict[str, PreferenceQuery] = field(default_factory=dict)   # issued, by id, in order
    choices: dict[str, int] = field(default_factory=dict)               # accepted label per query id
    label_msgs: dict[str, Label] = field(default_factory=dict)          # the accepted Label messages
    online: RewardEnsemble | PreferenceTransformerEnsemble | None = None   # the last model version
    config: dict = field(default_factory=dict)


def read_labels(path: str) -> LoggedLabels:
    """The queries and accepted labels of the log at ``path``; LogError where it has no queries."""
    out = LoggedLabels()
    sent: dict[str, Label] = {}
    accepted: set[str] = set()
    with LogReader(path) as log:
        out.config = log.summary().config or {}
        for m in log.messages([T.QUERIES_ISSUED, T.LABELS_ALL, T.ACKS_ALL, T.REWARD_MODEL]):
            msg = m.msg
            if isinstance(msg, PreferenceQuery):
                out.queries[msg.query_id] = msg
            elif isinstance(msg, Label):
                sent.setdefault(msg.query_id, msg)   # the first: the service accepts a query's label once
            elif isinstance(msg, LabelAck) and msg.accepted:
                accepted.add(msg.query_id)
            elif isinstance(msg, RewardModelSnapshot):
                out.online = model_from_snapshot(msg)
    for qid in out.queries:
        if qid in accepted and qid in sent:
            out.label_msgs[qid] = sent[qid]
            out.choices[qid] = sent[qid].choice
    if not out.queries:
        raise LogError(f"{path} has no queries/issued messages: it is not a preference run's log "
                       "(or it was recorded before queries were logged)")
    return out
