"""The codec: every schema round-trips; bad payloads raise MessageError naming topic and problem."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest

from pbrl.bus import schema as S
from pbrl.bus.topics import Topics, schema_for

from messages import examples

TOPIC = "pbrl/run-1/traj/actor-0"


def without_header(msg):
    copy = type(msg)()
    copy.CopyFrom(msg)
    copy.ClearField("header")
    copy.ClearField("end")
    return copy


@pytest.mark.parametrize("name", sorted(examples()))
def test_every_schema_round_trips(name):
    msg = examples()[name]
    S.stamp(msg.header, "run-1", "proc-7", seq=41, incarnation=99)
    payload = S.encode(msg)
    back = S.decode(payload, type(msg), topic=name)
    assert without_header(back) == without_header(msg)
    h = back.header
    assert (h.schema, h.schema_major, h.run_id, h.source_id, h.seq, h.incarnation) == (
        type(msg).DESCRIPTOR.full_name, 1, "run-1", "proc-7", 41, 99)
    assert h.stamp_ns > 0
    assert S.decode_any(payload) == back
    # decoded messages re-encode to the same bytes (no doubled end marker)
    assert S.encode(back) == payload


def test_every_message_type_has_a_topic_and_an_example():
    names = {type(m).DESCRIPTOR.full_name for m in examples().values()}
    assert names == set(S.SCHEMAS)
    for relative, msg in examples().items():
        if "#" not in relative and relative != "reward/predict":
            assert schema_for(relative) is type(msg), relative


@pytest.mark.parametrize("dtype", ["<f4", "<f8", "<f2", "|b1", "|u1", "|i1", "<i4", "<i8", "<u8"])
def test_arrays_keep_dtype_shape_and_values(dtype):
    rng = np.random.default_rng(1)
    a = (rng.standard_normal((3, 4, 5)) * 10).astype(dtype)
    b = S.unpack(S.pack(a))
    assert b.dtype == a.dtype and b.shape == a.shape
    np.testing.assert_array_equal(a, b)


def test_arrays_travel_little_endian_as_packed_bytes():
    a = np.arange(6, dtype=">i4").reshape(2, 3)
    msg = S.pack(a)
    assert msg.dtype == "<i4" and list(msg.shape) == [2, 3]
    assert msg.data == np.arange(6, dtype="<i4").tobytes()
    np.testing.assert_array_equal(S.unpack(msg), a)


def test_zero_length_and_scalar_arrays():
    assert S.unpack(S.pack(np.zeros((0, 17), np.float32))).shape == (0, 17)
    assert S.unpack(S.pack(np.float64(2.5))).item() == 2.5
    assert S.unpack(S.Array()).size == 0  # unset field


def test_object_arrays_are_refused():
    with pytest.raises(TypeError, match="only bool, int, uint and float"):
        S.pack(np.array(["a", "b"], dtype=object))


def encoded_chunk() -> bytes:
    msg = examples()["traj/actor-0"]
    S.stamp(msg.header, "run-1", "actor-0", 0)
    return S.encode(msg)


@pytest.mark.parametrize("payload", [
    b"",
    b"\x00",
    b"hello, not protobuf",
    bytes(range(256)) * 10,
    np.random.default_rng(0).bytes(4096),
])
def test_garbage_is_rejected_with_topic(payload):
    with pytest.raises(S.MessageError) as err:
        S.decode(payload, S.TrajectoryChunk, topic=TOPIC)
    assert err.value.topic == TOPIC and TOPIC in str(err.value)


def test_every_truncation_is_rejected():
    payload = encoded_chunk()
    for cut in list(range(0, len(payload), 97)) + [len(payload) - 1]:
        with pytest.raises(S.MessageError, match="truncated|end marker|not a valid"):
            S.decode(payload[:cut], S.TrajectoryChunk, topic=TOPIC)


def test_newer_major_version_is_refused_with_upgrade_hint():
    msg = examples()["labels/oracle-0"]
    payload = S.encode(msg)
    back = S.decode(payload, S.Label)
    back.header.schema_major = 2
    future = back.SerializeToString()  # as a newer writer would send it
    with pytest.raises(S.MessageError, match=r"version 2\.0 is newer than this reader's 1\.x: upgrade"):
        S.decode(future, S.Label, topic="pbrl/r/labels/x")
    newer_minor = S.decode(payload, S.Label)
    newer_minor.header.schema_minor = 7
    assert S.decode(newer_minor.SerializeToString(), S.Label).choice == S.Choice.RIGHT


def test_wrong_schema_for_topic_is_refused():
    payload = S.encode(examples()["labels/oracle-0"])
    with pytest.raises(S.MessageError, match="expected schema pbrl.TrajectoryChunk, payload says 'pbrl.Label'"):
        S.decode(payload, S.TrajectoryChunk, topic=TOPIC)


def test_array_with_wrong_byte_count_is_refused():
    arr = S.pack(np.zeros((4, 3), np.float32))
    arr.data = arr.data[:-4]
    with pytest.raises(S.MessageError, match=r"obs: 44 bytes for shape \(4, 3\)"):
        S.unpack(arr, "obs", TOPIC)


def test_label_values():
    assert [S.label_value(c) for c in (S.Choice.LEFT, S.Choice.RIGHT, S.Choice.EQUAL, S.Choice.SKIP)] == [
        1.0, 0.0, 0.5, None]


def test_topics_are_defined_once():
    t = Topics("run-1")
    assert t.traj("actor-0") == "pbrl/run-1/traj/actor-0"
    assert t.relative(t.labels("human-ann")) == "labels/human-ann"
    assert schema_for("status/learner/learner") is S.ProcessStatus
    assert schema_for("nothing/here") is None
    with pytest.raises(ValueError, match="only letters"):
        Topics("bad/run")


@pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None, reason="grpcio-tools not installed")
def test_generated_code_matches_proto(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "pbrl" / "bus" / "proto"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{root}", f"--python_out={tmp_path}",
                    str(root / "pbrl.proto")], check=True)
    assert (tmp_path / "pbrl_pb2.py").read_text() == (root / "pbrl_pb2.py").read_text(), (
        "pbrl/bus/proto/pbrl_pb2.py is stale: regenerate it (command at the top of pbrl.proto)")
