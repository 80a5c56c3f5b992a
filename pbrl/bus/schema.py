"""The one schema module: every message pbrl sends, its version, and the codec.

Messages are protobuf (defined in ``pbrl/bus/proto/pbrl.proto``); the same bytes go on the wire and
into the MCAP log, where the schema is registered so standard MCAP tools decode them.

    >>> chunk = TrajectoryChunk(obs=pack(np.zeros((64, 17), np.float32)))
    >>> stamp(chunk.header, "run-1", "actor-0", seq=0)
    >>> payload = encode(chunk)
    >>> decode(payload, TrajectoryChunk, topic="pbrl/run-1/traj/actor-0").obs.shape
    [64, 17]

Every top-level message ends with field 2047 (``end``), which :func:`encode` appends and
:func:`decode` checks before parsing: a truncated payload never decodes as a shorter message.
"""

from __future__ import annotations

import math
import os
import struct
import time
from typing import TypeVar

import numpy as np
from google.protobuf.message import DecodeError as _ProtobufDecodeError
from google.protobuf.message import Message

from pbrl.bus.proto.pbrl_pb2 import (  # noqa: F401  (re-exported: the message types live here)
    Array,
    Choice,
    Credit,
    FlowControl,
    Header,
    Label,
    LabelAck,
    Metrics,
    NamedArray,
    PolicyWeights,
    PreferenceQuery,
    ProcessStatus,
    RewardModelSnapshot,
    RewardPredictReply,
    RewardPredictRequest,
    Segment,
    TrajectoryChunk,
)

M = TypeVar("M", bound=Message)

# name -> (class, major, minor). Bump the major version when an older reader could misread a
# message; such readers then refuse it with a clear error instead of guessing.
SCHEMAS: dict[str, tuple[type[Message], int, int]] = {
    cls.DESCRIPTOR.full_name: (cls, 1, 0)
    for cls in (
        TrajectoryChunk,
        PolicyWeights,
        FlowControl,
        RewardModelSnapshot,
        RewardPredictRequest,
        RewardPredictReply,
        PreferenceQuery,
        Label,
        LabelAck,
        Metrics,
        ProcessStatus,
    )
}

END_MARKER = 0x4C524250  # b"PBRL" little-endian
_END_FIELD = 2047
_END_BYTES = bytes(
    [((_END_FIELD << 3) | 5) & 0x7F | 0x80, ((_END_FIELD << 3) | 5) >> 7]
) + struct.pack("<I", END_MARKER)

_ALLOWED_KINDS = "biuf"  # bool, signed, unsigned, float


class MessageError(ValueError):
    """A payload that is not a valid pbrl message: garbage, truncated, wrong schema or version.

    ``topic`` names where it came from; the text says what is wrong.
    """

    def __init__(self, topic: str, problem: str):
        self.topic = topic
        self.problem = problem
        super().__init__(f"bad message on {topic or '<no topic>'}: {problem}")


def schema_name(cls_or_msg: type[Message] | Message) -> str:
    return cls_or_msg.DESCRIPTOR.full_name


def new_incarnation() -> int:
    """A 64-bit number that differs between two starts of the same process."""
    return int.from_bytes(os.urandom(8), "little")


def stamp(header: Header, run_id: str, source_id: str, seq: int, incarnation: int = 0) -> None:
    """Fill a message's header. The schema fields are set by :func:`encode`."""
    header.run_id = run_id
    header.source_id = source_id
    header.seq = seq
    header.incarnation = incarnation
    header.stamp_ns = time.time_ns()


def encode(msg: Message) -> bytes:
    """Serialize a top-level message, setting its schema name and version."""
    name = schema_name(msg)
    try:
        _, major, minor = SCHEMAS[name]
    except KeyError:
        raise TypeError(f"{name} is not a top-level pbrl message") from None
    header = msg.header
    header.schema = name
    header.schema_major = major
    header.schema_minor = minor
    msg.ClearField("end")  # set when msg was decoded; encode appends its own
    return msg.SerializeToString(deterministic=True) + _END_BYTES


def decode(payload: bytes | bytearray | memoryview, cls: type[M], topic: str = "") -> M:
    """Parse and validate a payload as ``cls``; raises :class:`MessageError` if it is not one."""
    data = bytes(payload)
    expected = schema_name(cls)
    if not data.endswith(_END_BYTES):
        raise MessageError(
            topic,
            f"payload of {len(data)} bytes does not end with the pbrl end marker: "
            "truncated, or not a pbrl message",
        )
    msg = cls()
    try:
        msg.ParseFromString(data)
    except _ProtobufDecodeError as exc:
        other = _schema_named_in(data)
        if other and other != expected:
            raise MessageError(topic, f"expected schema {expected}, payload says {other!r}") from None
        raise MessageError(topic, f"not a valid {expected} protobuf ({exc})") from None
    _check_header(msg, expected, topic)
    return msg


def _schema_named_in(data: bytes) -> str:
    holder = _HeaderOnly()
    try:
        holder.ParseFromString(data)
    except _ProtobufDecodeError:
        return ""
    return holder.header.schema


def peek_header(payload: bytes, topic: str = "") -> Header:
    """Read only the header of any pbrl message (field 1 of every top-level message)."""
    data = bytes(payload)
    if not data.endswith(_END_BYTES):
        raise MessageError(topic, "payload does not end with the pbrl end marker")
    holder = _HeaderOnly()
    try:
        holder.ParseFromString(data)
    except _ProtobufDecodeError as exc:
        raise MessageError(topic, f"not a valid pbrl message ({exc})") from None
    if not holder.HasField("header") or holder.header.schema not in SCHEMAS:
        raise MessageError(topic, f"unknown schema {holder.header.schema!r}")
    return holder.header


def decode_any(payload: bytes, topic: str = "") -> Message:
    """Decode a payload whose type is named by its own header."""
    header = peek_header(payload, topic)
    return decode(payload, SCHEMAS[header.schema][0], topic)


def _check_header(msg: Message, expected: str, topic: str) -> None:
    if not msg.HasField("header"):
        raise MessageError(topic, f"{expected} has no header")
    h = msg.header
    if h.schema != expected:
        raise MessageError(topic, f"expected schema {expected}, payload says {h.schema!r}")
    _, major, _ = SCHEMAS[expected]
    if h.schema_major > major:
        raise MessageError(
            topic,
            f"{expected} schema version {h.schema_major}.{h.schema_minor} is newer than this "
            f"reader's {major}.x: upgrade pbrl to read it",
        )
    if h.schema_major < 1:
        raise MessageError(topic, f"{expected} has no schema version")


# A message type with only field 1 (Header) parses the header of any top-level message and skips
# the rest as unknown fields.
def _header_only_class():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    header_file = descriptor_pb2.FileDescriptorProto()
    Header.DESCRIPTOR.file.CopyToProto(header_file)
    pool.Add(header_file)
    f = descriptor_pb2.FileDescriptorProto(
        name="pbrl_header_only.proto", package="pbrl_internal", dependency=[header_file.name]
    )
    m = f.message_type.add(name="HeaderOnly")
    m.field.add(
        name="header",
        number=1,
        type=descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE,
        type_name=".pbrl.Header",
        label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
    )
    pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("pbrl_internal.HeaderOnly"))


_HeaderOnly = _header_only_class()  # type: ignore[misc]


# ---------------------------------------------------------------------------- arrays


def pack(array: np.ndarray, out: Array | None = None) -> Array:
    """numpy array -> Array (packed little-endian bytes). Writes into ``out`` when given."""
    a = array if isinstance(array, np.ndarray) else np.asarray(array)
    dtype = a.dtype
    if dtype.kind not in _ALLOWED_KINDS:
        raise TypeError(f"cannot pack dtype {dtype}: only bool, int, uint and float travel")
    if dtype.byteorder == ">":
        a = a.astype(dtype.newbyteorder("<"))
    msg = Array() if out is None else out
    msg.dtype = a.dtype.str
    msg.shape[:] = a.shape
    msg.data = a.tobytes()
    return msg


def unpack(msg: Array, field: str = "array", topic: str = "") -> np.ndarray:
    """Array -> read-only numpy view of its bytes. An unset Array unpacks to an empty float32."""
    code = msg.dtype
    if not code:
        return np.empty((0,), np.float32)
    dtype = _DTYPES.get(code) or _checked_dtype(code, field, topic)
    shape = tuple(msg.shape)
    data = msg.data
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise MessageError(
            topic, f"{field}: {len(data)} bytes for shape {shape} of {dtype} ({expected} expected)"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


_DTYPES: dict[str, np.dtype] = {}


def _checked_dtype(code: str, field: str, topic: str) -> np.dtype:
    try:
        dtype = np.dtype(code)
    except TypeError:
        raise MessageError(topic, f"{field}: unknown dtype {code!r}") from None
    if dtype.kind not in _ALLOWED_KINDS or dtype.byteorder == ">":
        raise MessageError(topic, f"{field}: dtype {code!r} is not allowed")
    _DTYPES[code] = dtype
    return dtype


def pack_named(tensors: dict[str, np.ndarray], into) -> None:
    """Append ``{name: array}`` to a repeated NamedArray field."""
    for name, value in tensors.items():
        item = into.add()
        item.name = name
        pack(value, item.array)


def unpack_named(items, topic: str = "") -> dict[str, np.ndarray]:
    return {item.name: unpack(item.array, item.name, topic) for item in items}


def label_value(choice: int) -> float | None:
    """P[σ⁰ ≻ σ¹] that a choice states: LEFT 1, RIGHT 0, EQUAL 0.5; None for SKIP."""
    return {Choice.LEFT: 1.0, Choice.RIGHT: 0.0, Choice.EQUAL: 0.5}.get(choice)
