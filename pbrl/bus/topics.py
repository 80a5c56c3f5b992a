"""Every key expression pbrl uses, relative to ``pbrl/<run_id>/``, and the schema each carries.

    >>> Topics("run-1").traj("actor-0")
    'pbrl/run-1/traj/actor-0'
    >>> schema_for("traj/actor-0") is TrajectoryChunk
    True
"""

from __future__ import annotations

from dataclasses import dataclass

from google.protobuf.message import Message

from pbrl.bus.schema import (
    FlowControl,
    Label,
    LabelAck,
    Metrics,
    PolicyWeights,
    PreferenceQuery,
    ProcessStatus,
    RewardModelSnapshot,
    RewardPredictReply,
    TrajectoryChunk,
)

ROOT = "pbrl"

# the relative keys (under pbrl/<run>/): fixed ones, per-process patterns, and the per-process keys
EVERYTHING = "**"
TRAJ_ALL = "traj/*"
POLICY_WEIGHTS = "policy/weights"
POLICY_LATEST = "policy/latest"
FLOW_CREDITS = "flow/credits"
REWARD_MODEL = "reward/model"
REWARD_LATEST = "reward/latest"
REWARD_PREDICT = "reward/predict"
QUERIES_NEXT_ALL = "queries/next/*"
QUERIES_ISSUED = "queries/issued"
LABELS_ALL = "labels/*"
ACKS_ALL = "acks/*"
METRICS_ALL = "metrics/*"
STATUS_ALL = "status/*/*"


def traj_key(actor_id: str) -> str:
    return f"traj/{actor_id}"


def queries_next_key(labeler_id: str) -> str:
    return f"queries/next/{labeler_id}"


def labels_key(labeler_id: str) -> str:
    return f"labels/{labeler_id}"


def acks_key(labeler_id: str) -> str:
    return f"acks/{labeler_id}"


def metrics_key(source_id: str) -> str:
    return f"metrics/{source_id}"


def status_key(role: str, process_id: str) -> str:
    return f"status/{role}/{process_id}"


def names_of(process_id: str) -> str:
    """The chunk matching every ``<process_id>.<name>`` labeler id (not ``process_id`` itself):
    zenoh's ``$*`` matches within one chunk."""
    return f"{process_id}.$*"


# relative key pattern -> message type put there (for queryables: the reply type)
TOPIC_SCHEMAS: dict[str, type[Message]] = {
    TRAJ_ALL: TrajectoryChunk,
    POLICY_WEIGHTS: PolicyWeights,
    POLICY_LATEST: PolicyWeights,
    FLOW_CREDITS: FlowControl,
    REWARD_MODEL: RewardModelSnapshot,
    REWARD_LATEST: RewardModelSnapshot,
    REWARD_PREDICT: RewardPredictReply,
    QUERIES_NEXT_ALL: PreferenceQuery,
    QUERIES_ISSUED: PreferenceQuery,
    LABELS_ALL: Label,
    ACKS_ALL: LabelAck,
    METRICS_ALL: Metrics,
    STATUS_ALL: ProcessStatus,
}

# the first chunk of the keys that name their sender in the second ("traj" of traj/<id>)
PER_SOURCE = frozenset(p.split("/")[0] for p in TOPIC_SCHEMAS if p.split("/")[1:2] == ["*"])

_SEGMENT_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


def check_name(kind: str, name: str) -> str:
    """Run, role and process ids become key-expression chunks: keep them plain."""
    if not name or not set(name) <= _SEGMENT_CHARS:
        raise ValueError(
            f"{kind} {name!r} must be non-empty and use only letters, digits, '-', '_' and '.'"
        )
    return name


def owns_labeler(process_id: str, labeler_id: str) -> bool:
    """Whether ``labeler_id`` is one of ``process_id``'s labeler ids: the process id itself, or
    ``<process_id>.<name>`` (the human page's annotators). The key ``labels/<labeler_id>`` (and
    ``queries/next/<labeler_id>``, ``acks/<labeler_id>``) thereby names the process that may use
    it, which a router's access control can bind to that process's identity.

        >>> owns_labeler("labeler-human", "labeler-human.alice"), owns_labeler("lab", "lab2")
        (True, False)
    """
    if not process_id or not labeler_id.startswith(process_id):
        return False
    rest = labeler_id[len(process_id):]
    return rest == "" or (rest.startswith(".") and len(rest) > 1)


def match(pattern: str, relative_key: str) -> bool:
    """Whether a relative key matches a pattern where ``*`` is one chunk and ``**`` any rest."""
    p, k = pattern.split("/"), relative_key.split("/")
    for i, part in enumerate(p):
        if part == "**":
            return True
        if i >= len(k) or (part != "*" and part != k[i]):
            return False
    return len(p) == len(k)


def schema_for(relative_key: str) -> type[Message] | None:
    for pattern, cls in TOPIC_SCHEMAS.items():
        if match(pattern, relative_key):
            return cls
    return None


@dataclass(frozen=True)
class Topics:
    """Absolute key expressions of one run."""

    run_id: str

    def __post_init__(self):
        check_name("run id", self.run_id)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    def key(self, relative: str) -> str:
        return f"{self.prefix}/{relative}"

    def relative(self, key: str) -> str:
        """'pbrl/<run>/traj/a0' -> 'traj/a0'; raises ValueError for another run's key."""
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not under {head}")
        return key[len(head):]

    @property
    def everything(self) -> str:
        return self.key(EVERYTHING)

    def traj(self, actor_id: str) -> str:
        return self.key(traj_key(actor_id))

    @property
    def traj_all(self) -> str:
        return self.key(TRAJ_ALL)

    @property
    def policy_weights(self) -> str:
        return self.key(POLICY_WEIGHTS)

    @property
    def policy_latest(self) -> str:
        return self.key(POLICY_LATEST)

    @property
    def flow_credits(self) -> str:
        return self.key(FLOW_CREDITS)

    @property
    def reward_model(self) -> str:
        return self.key(REWARD_MODEL)

    @property
    def reward_latest(self) -> str:
        return self.key(REWARD_LATEST)

    @property
    def reward_predict(self) -> str:
        return self.key(REWARD_PREDICT)

    def queries_next(self, labeler_id: str) -> str:
        """Where ``labeler_id`` pulls its next query (``?lease_s=S``): the key names the labeler."""
        return self.key(queries_next_key(labeler_id))

    @property
    def queries_next_all(self) -> str:
        """What the reward service serves: every labeler's ``queries/next/<labeler_id>``."""
        return self.key(QUERIES_NEXT_ALL)

    def queries_next_labeler(self, key: str) -> str:
        """The labeler id of a ``queries/next/<labeler_id>`` key of this run; ValueError for any
        other key (a wildcard one included).

            >>> Topics("r").queries_next_labeler("pbrl/r/queries/next/labeler-human.alice")
            'labeler-human.alice'
        """
        relative = self.relative(key)
        labeler_id = relative.rpartition("/")[2]
        if not match(QUERIES_NEXT_ALL, relative):
            raise ValueError(f"ask on queries/next/<your labeler id>, not {relative[:80]!r}")
        return check_name("labeler id", labeler_id)

    @property
    def queries_issued(self) -> str:
        """Every query the reward service issues, once, when it issues it (for the log)."""
        return self.key(QUERIES_ISSUED)

    def labels(self, labeler_id: str) -> str:
        return self.key(labels_key(labeler_id))

    @property
    def labels_all(self) -> str:
        return self.key(LABELS_ALL)

    def acks(self, labeler_id: str) -> str:
        return self.key(acks_key(labeler_id))

    @property
    def acks_all(self) -> str:
        return self.key(ACKS_ALL)

    def acks_of_names(self, process_id: str) -> str:
        """The acks of every ``<process_id>.<name>`` labeler (not of ``process_id`` itself:
        that is :meth:`acks`)."""
        return self.key(acks_key(names_of(process_id)))

    def metrics(self, source_id: str) -> str:
        return self.key(metrics_key(source_id))

    def status(self, role: str, process_id: str) -> str:
        return self.key(status_key(role, process_id))

    @property
    def status_all(self) -> str:
        return self.key(STATUS_ALL)
