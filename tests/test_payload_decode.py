"""protocol.topics.decode never raises: whatever arrives, a payload or a DecodeError value.

Property tests (derandomized: the same examples every run) over arbitrary bytes, text, JSON
documents and mutations of genuine payloads, then the specific hostile inputs: deep nesting, huge
payloads, NaN/Infinity literals, numbers out of range, wrong types, unknown fields, non-UTF-8.
"""

from __future__ import annotations

import json
from array import array

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.topics import (
    MAX_PAYLOAD_BYTES,
    CountBatch,
    DecodeError,
    Detection,
    Formation,
    TargetTrack,
    VehicleState,
    decode,
    encode,
)

KINDS = (CountBatch, TargetTrack, VehicleState, Formation, Detection)
FIELDS = ["v", "t", "t0", "t1", "sysid", "seq", "counts", "cross_section_m2", "pos_enu", "vel_enu", "mode",
          "sysids", "goals_enu", "weights", "decision", "refused", "reason", "data_link_up", "gaps"]
SAMPLES = [
    CountBatch(sysid=2, seq=7, t0=10.0, t1=10.1, counts=3, cross_section_m2=2.77e-6),
    TargetTrack(t=1.0, pos_enu=(1.0, 2.0, 0.0), vel_enu=(0.5, 0.0, 0.0)),
    VehicleState(t=2.0, sysid=3, mode="OFFBOARD", goal_enu=(1.0, 1.0, 2.0), phi=0.3),
    Formation(t=3.0, sysids=[1, 2], goals_enu=[(0.0, 1.0, 2.0), (1.0, 0.0, 2.0)], weights=[0.5, 0.5]),
    Detection(t=4.0, decision="inconclusive", reason="detector data missing: vehicle 2 for 6.3 s",
              refused={"overlap": 3, "rate": 1}, data_link_up=False),
]

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.sampled_from(FIELDS) | st.text(max_size=5),
                                                                inner, max_size=6),
    max_leaves=30,
)


def _check(data: object, kind: type) -> None:
    """decode gives the kind or a DecodeError, and a payload it gives encodes and decodes again the same."""
    got = decode(data, kind)  # type: ignore[arg-type]
    assert isinstance(got, kind | DecodeError), got
    if isinstance(got, DecodeError):
        assert got.kind == kind.__name__ and got.reason and str(got)
    else:
        assert decode(encode(got), kind) == got


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=200), st.sampled_from(KINDS))
def test_any_bytes(data: bytes, kind: type) -> None:
    _check(data, kind)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.text(max_size=200), st.sampled_from(KINDS))
def test_any_text_lone_surrogates_included(data: str, kind: type) -> None:
    _check(data, kind)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.dictionaries(st.sampled_from(FIELDS), json_values, max_size=8), st.sampled_from(KINDS),
       st.booleans())
def test_any_json_object(obj: dict, kind: type, versioned: bool) -> None:
    if versioned:
        obj = {**obj, "v": 1}  # past the version check, into the payload's own fields
    _check(json.dumps(obj).encode(), kind)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.sampled_from(range(len(SAMPLES))), st.data())
def test_mutated_genuine_payloads(which: int, data: st.DataObject) -> None:
    raw = bytearray(encode(SAMPLES[which]))
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(raw)))
        op = data.draw(st.sampled_from(["flip", "insert", "delete"]))
        if op == "flip" and at < len(raw):
            raw[at] = data.draw(st.integers(0, 255))
        elif op == "insert":
            raw[at:at] = data.draw(st.sampled_from([b"[", b"{", b"NaN", b"-Infinity", b"1e999", b"\xff", b'"',
                                                    b"99999999999999999999999", b",", b"null"]))
        elif at < len(raw):
            del raw[at]
    for kind in KINDS:
        _check(bytes(raw), kind)


def test_genuine_payloads_decode_from_any_buffer() -> None:
    for p in SAMPLES:
        raw = encode(p)
        for data in (raw, bytearray(raw), memoryview(raw), msgspec.Raw(raw), raw.decode()):
            assert decode(data, type(p)) == p


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"[" * 100_000, "not parsed"),
        (b"[" * 60_000, "no version field"),
        (b'{"v": 1, "t": ' + b"[" * 60_000, "nested too deeply"),
        (b'{"v": 1, "future_field": ' + b"[" * 30_000 + b"]" * 30_000 + b"}", "nested too deeply"),
        (b'{"v": 1, "x": ' + b'{"a": ' * 5_000 + b"1" + b"}" * 5_000 + b"}", "nested too deeply"),
        (b'{"v": 1, "t": NaN}', "malformed"),
        (b'{"v": 1, "t": Infinity}', "malformed"),
        (b'{"v": 1, "t": -Infinity}', "malformed"),
        (b'{"v": 1, "t": 1e400}', "out of range"),
        (b'{"v": 1, "t": 1' + b"0" * 400 + b"}", "out of range"),
        (b'{"v": 1, "t": "1.0"}', "Expected `float`"),
        (b'{"v": 1, "t": true}', "Expected `float`"),
        (b'{"v": 1, "pos_enu": {"x": 1}}', "Expected `array`"),
        (b'{"v": 1, "future_field": "\xff\xfe"}', "not UTF-8"),
        (b'{"v": 1, "t": 1.0}\xff', "malformed"),
        (b'{"v": 99999999999999999999999999}', "no version field"),
        (b'{"v": 1.0}', "no version field"),
        (b"", "no version field"),
    ],
)
def test_hostile_inputs_give_a_decode_error(data: bytes, reason: str) -> None:
    got = decode(data, TargetTrack)
    assert isinstance(got, DecodeError), got
    assert reason in got.reason


def test_a_huge_payload_is_refused_before_it_is_parsed() -> None:
    pad = MAX_PAYLOAD_BYTES - len(b'{"v": 1, "t": 2.0, "pad": ""}')
    at_limit = b'{"v": 1, "t": 2.0, "pad": "' + b"x" * pad + b'"}'
    assert len(at_limit) == MAX_PAYLOAD_BYTES
    assert decode(at_limit, TargetTrack) == TargetTrack(t=2.0)  # an unknown field, ignored
    over = at_limit[:-2] + b'x"}'
    for data in (over, bytearray(over), memoryview(over), over.decode(), b"[" * (10 * MAX_PAYLOAD_BYTES)):
        got = decode(data, TargetTrack)
        assert isinstance(got, DecodeError) and "not parsed" in got.reason
        assert str(MAX_PAYLOAD_BYTES) in got.reason


@pytest.mark.parametrize(
    ("data", "kind", "reason"),
    [
        (b'{"v": 1, "counts": 4294967296}', CountBatch, "<= 4294967295"),
        (b'{"v": 1, "seq": 9223372036854775808}', CountBatch, "<= 9223372036854775807"),
        (b'{"v": 1, "gaps": 1' + b"0" * 30 + b"}", Detection, "<="),
        (b'{"v": 1, "refused": {"overlap": -1}}', Detection, ">= 0"),
        (b'{"v": 1, "refused": ["overlap"]}', Detection, "Expected `object`"),
        (b'{"v": 1, "decision": "maybe"}', Detection, "maybe"),
        (b'{"v": 1, "cross_section_m2": -1e-6}', CountBatch, "> 0"),
        (b'{"v": 1, "t0": -1e308, "t1": 1e308, "counts": 1.5}', CountBatch, "Expected `int`"),
    ],
)
def test_wrong_types_and_out_of_range_fields(data: bytes, kind: type, reason: str) -> None:
    got = decode(data, kind)
    assert isinstance(got, DecodeError), got
    assert reason in got.reason


def test_unknown_fields_are_accepted_and_ignored() -> None:
    # Forward compatibility: a newer v1 writer may add fields; nothing of them is kept.
    got = decode(b'{"v": 1, "t": 2.0, "new": {"deep": [1, 2, {"x": null}]}, "other": "text"}', TargetTrack)
    assert got == TargetTrack(t=2.0)
    assert not hasattr(got, "new")


def test_a_count_batch_need_not_state_its_cross_section() -> None:
    got = decode(b'{"v": 1, "sysid": 2, "t0": 1.0, "t1": 1.1, "counts": 0}', CountBatch)
    assert isinstance(got, CountBatch) and got.cross_section_m2 is None


def test_a_detection_of_an_older_writer_reads_with_the_new_fields_defaulted() -> None:
    got = decode(b'{"v": 1, "t": 1.0, "decision": "not_radioactive", "gaps": 2}', Detection)
    assert isinstance(got, Detection)
    assert (got.reason, got.refused, got.data_link_up) == (None, {}, True)


def test_inputs_that_are_no_payload_at_all() -> None:
    for data in (None, 5, 1.5, ["{}"], {"v": 1}, object()):
        got = decode(data, TargetTrack)  # type: ignore[arg-type]
        assert isinstance(got, DecodeError) and "not bytes or str" in got.reason
    assert isinstance(decode(array("d", [1.0, 2.0]), TargetTrack), DecodeError)  # a buffer, not JSON
    assert isinstance(decode(b'{"v": 1}', dict), DecodeError)  # type: ignore[arg-type]
