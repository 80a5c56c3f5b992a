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

# relative key pattern -> message type put there (for queryables: the reply type)
TOPIC_SCHEMAS: dict[str, type[Message]] = {
    "traj/*": TrajectoryChunk,
    "policy/weights": PolicyWeights,
    "policy/latest": PolicyWeights,
    "flow/credits": FlowControl,
    "reward/model": RewardModelSnapshot,
    "reward/latest": RewardModelSnapshot,
    "reward/predict": RewardPredictReply,
    "queries/next/*": PreferenceQuery,
    "queries/issued": PreferenceQuery,
    "labels/*": Label,
    "acks/*": LabelAck,
    "metrics/*": Metrics,
    "status/*/*": ProcessStatus,
}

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
        return self.key("**")

    def traj(self, actor_id: str) -> str:
        return self.key(f"traj/{actor_id}")

    @property
    def traj_all(self) -> str:
        return self.key("traj/*")

    @property
    def policy_weights(self) -> str:
        return self.key("policy/weights")

    @property
    def policy_latest(self) -> str:
        return self.key("policy/latest")

    @property
    def flow_credits(self) -> str:
        return self.key("flow/credits")

    @property
    def reward_model(self) -> str:
        return self.key("reward/model")

    @property
    def reward_latest(self) -> str:
        return self.key("reward/latest")

    @property
    def reward_predict(self) -> str:
        return self.key("reward/predict")

    def queries_next(self, labeler_id: str) -> str:
        """Where ``labeler_id`` pulls its next query (``?lease_s=S``): the key names the labeler."""
        return self.key(f"queries/next/{labeler_id}")

    @property
    def queries_next_all(self) -> str:
        """What the reward service serves: every labeler's ``queries/next/<labeler_id>``."""
        return self.key("queries/next/*")

    def queries_next_labeler(self, key: str) -> str:
        """The labeler id of a ``queries/next/<labeler_id>`` key of this run; ValueError for any
        other key (a wildcard one included).

            >>> Topics("r").queries_next_labeler("pbrl/r/queries/next/labeler-human.alice")
            'labeler-human.alice'
        """
        relative = self.relative(key)
        head, _, labeler_id = relative.rpartition("/")
        if head != "queries/next":
            raise ValueError(f"ask on queries/next/<your labeler id>, not {relative[:80]!r}")
        return check_name("labeler id", labeler_id)

    @property
    def queries_issued(self) -> str:
        """Every query the reward service issues, once, when it issues it (for the log)."""
        return self.key("queries/issued")

    def labels(self, labeler_id: str) -> str:
        return self.key(f"labels/{labeler_id}")

    @property
    def labels_all(self) -> str:
        return self.key("labels/*")

    def acks(self, labeler_id: str) -> str:
        return self.key(f"acks/{labeler_id}")

    @property
    def acks_all(self) -> str:
        return self.key("acks/*")

    def acks_of_names(self, process_id: str) -> str:
        """The acks of every ``<process_id>.<name>`` labeler (not of ``process_id`` itself:
        that is :meth:`acks`); zenoh's ``$*`` matches within one chunk."""
        return self.key(f"acks/{process_id}.$*")

    def metrics(self, source_id: str) -> str:
        return self.key(f"metrics/{source_id}")

    def status(self, role: str, process_id: str) -> str:
        return self.key(f"status/{role}/{process_id}")

    @property
    def status_all(self) -> str:
        return self.key("status/*/*")
