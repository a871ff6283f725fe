"""gcs.report.mcap: the synthetic run of tests/test_report.py as telemetry.mcap, read back with ``mcap``.

The FrameTransforms messages are protobuf (foxglove-sdk's typed channels); they are decoded here by
a few lines of protobuf wire format, against field numbers checked on a message foxglove encodes.
"""

from __future__ import annotations

import json
import struct
from collections import Counter
from pathlib import Path

import msgspec
import pytest
from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3
from mcap.reader import make_reader
from test_report import FLEET, T0, make_run_dir, target_pos, vehicle_pos, zenoh_lines

from gcs.report import SUMMARY_FILE, render
from gcs.report.mcap import MCAP_FILE, SCENE_TOPIC, TF_TOPIC, payload_schema, write_mcap
from protocol.topics import CountBatch, Detection, Formation, TargetTrack, VehicleState
from protocol.world import Box, Cylinder, Scenario, Sphere, Workspace, load_scenario

PRE = f"radswarm/{FLEET}"


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    return make_run_dir(tmp_path / "run")


def recorded_per_key() -> Counter[str]:
    """Samples per key that carry a payload or a liveliness change (not malformed ones)."""
    return Counter(r["key"] for r in zenoh_lines() if "payload" in r or "alive" in r)


# --------------------------------------------------------------------------- protobuf, by hand


def _varint(b: bytes, i: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        c = b[i]
        i += 1
        n |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return n, i


def fields(b: bytes) -> dict[int, list[int | float | bytes]]:
    """Protobuf wire format: field number -> values (varints as int, fixed64 as double, bytes)."""
    out: dict[int, list[int | float | bytes]] = {}
    i = 0
    while i < len(b):
        tag, i = _varint(b, i)
        num, wire = tag >> 3, tag & 7
        if wire == 0:
            v, i = _varint(b, i)
        elif wire == 1:
            v, i = struct.unpack_from("<d", b, i)[0], i + 8
        elif wire == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif wire == 5:
            v, i = struct.unpack_from("<f", b, i)[0], i + 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(num, []).append(v)
    return out


def decode_transforms(data: bytes) -> list[dict]:
    """FrameTransforms{1: FrameTransform{1 timestamp{1 sec, 2 nsec}, 2 parent, 3 child, 4 translation}}."""
    out = []
    for raw in fields(data).get(1, []):
        f = fields(raw)
        ts = fields(f[1][0]) if 1 in f else {}
        tr = fields(f[4][0]) if 4 in f else {}
        out.append({"ns": ts.get(1, [0])[0] * 1_000_000_000 + ts.get(2, [0])[0],
                    "parent": f.get(2, [b""])[0].decode(), "child": f.get(3, [b""])[0].decode(),
                    "xyz": tuple(tr.get(k, [0.0])[0] for k in (1, 2, 3))})
    return out


def test_the_hand_decoder_reads_what_foxglove_encodes() -> None:
    msg = FrameTransforms(transforms=[FrameTransform(
        timestamp=Timestamp(12, 34), parent_frame_id="map", child_frame_id="uav7",
        translation=Vector3(x=1.5, y=-2.25, z=3.0), rotation=Quaternion(x=0, y=0, z=0, w=1))])
    assert decode_transforms(msg.encode()) == [
        {"ns": 12_000_000_034, "parent": "map", "child": "uav7", "xyz": (1.5, -2.25, 3.0)}]


# --------------------------------------------------------------------------- the file


def read(path: Path):
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, m.log_time, m.publish_time, m.data) for _, ch, m in reader.iter_messages()]
    return summary, messages


def test_write_mcap_holds_every_recorded_key_the_transforms_and_the_scene(run_dir: Path) -> None:
    world = Scenario(workspace=Workspace(min=(-10, -10, 0), max=(10, 10, 10)), obstacles=[
        Box(center=(0.0, 4.0, 1.5), size=(1.6, 1.6, 3.0)),
        Cylinder(center=(2.0, 2.0, 1.0), radius=0.7, height=2.0),
        Sphere(center=(-3.0, 3.0, 2.0), radius=0.5)])
    path = write_mcap(run_dir, world)
    assert path == run_dir / MCAP_FILE
    assert not list(run_dir.glob(".*.tmp"))
    summary, messages = read(path)

    recorded = recorded_per_key()
    topics = {ch.topic: ch for ch in summary.channels.values()}
    assert set(topics) == {*recorded, TF_TOPIC, SCENE_TOPIC}
    schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in topics.values() if ch.schema_id}
    kinds = {f"{PRE}/target/track": TargetTrack, f"{PRE}/detection": Detection, f"{PRE}/formation": Formation,
             f"{PRE}/vehicle/1/state": VehicleState, f"{PRE}/vehicle/1/counts": CountBatch}
    for key, kind in kinds.items():
        assert topics[key].message_encoding == "json"
        assert (schemas[key].name, schemas[key].encoding) == (f"radswarm.{kind.__name__}", "jsonschema")
        assert json.loads(schemas[key].data) == json.loads(json.dumps(payload_schema(kind)))
    assert (schemas[f"{PRE}/alive/gcs"].name, schemas[f"{PRE}/alive/gcs"].encoding) == \
        ("radswarm.Liveliness", "jsonschema")
    assert (schemas[TF_TOPIC].name, schemas[TF_TOPIC].encoding) == ("foxglove.FrameTransforms", "protobuf")
    assert (schemas[SCENE_TOPIC].name, schemas[SCENE_TOPIC].encoding) == ("foxglove.SceneUpdate", "protobuf")

    counts = summary.statistics.channel_message_counts
    for key, n in recorded.items():
        assert counts[topics[key].id] == n, key
    assert Counter(t for t, *_ in messages if t in recorded) == recorded

    # The payloads are the recorded ones, at the receive time t, in log-time order.
    by_key = [(r["t"], r["payload"]) for r in zenoh_lines() if r["key"] == f"{PRE}/detection"]
    got = [(lt, json.loads(d)) for t, lt, _, d in messages if t == f"{PRE}/detection"]
    assert [p for _, p in got] == [p for _, p in by_key]
    assert [lt for lt, _ in got] == [round(t * 1e9) for t, _ in by_key]
    assert msgspec.json.decode(json.dumps(got[-1][1]), type=Detection).decision == "radioactive"
    assert [json.loads(d) for t, _, _, d in messages if t == f"{PRE}/alive/gcs"] == [{"alive": True},
                                                                                    {"alive": False}]
    times = [lt for _, lt, _, _ in messages]
    assert times == sorted(times)

    # Transforms: map -> uav1..3 at every tlog position (201 each, 20 Hz, shared instants).
    tfs = [(lt, decode_transforms(d)) for t, lt, _, d in messages if t == TF_TOPIC]
    assert len(tfs) == 201 and counts[topics[TF_TOPIC].id] == 201
    for lt, transforms in tfs:
        assert [x["child"] for x in transforms] == ["uav1", "uav2", "uav3"]
        assert {x["parent"] for x in transforms} == {"map"} and {x["ns"] for x in transforms} == {lt}
    t_last, last = tfs[-1]
    assert t_last == round((T0 + 10.0) * 1e9)
    # MAV 2 at t = 10 s is at (3, 4, 1) ENU (not NED: z up).
    assert last[1]["xyz"] == pytest.approx(vehicle_pos(2, 10.0), abs=1e-6)
    assert tfs[0][1][2]["xyz"] == pytest.approx(vehicle_pos(3, 0.0), abs=1e-6)

    # Scene: the world first, then one update per target sample (101) and formation sample (11).
    scene = [d for t, _, _, d in messages if t == SCENE_TOPIC]
    assert len(scene) == 1 + 101 + 11
    assert all(lt >= round(T0 * 1e9) for _, lt, _, _ in messages)
    blob = b"".join(scene)
    for name in (b"obstacle/0", b"obstacle/1", b"obstacle/2", b"vehicle/1", b"vehicle/3", b"target",
                 b"formation", b"uav2"):
        assert name in blob, name
    # The first target update puts it at the track's first position (x = -5, y = -2, z = 0 + 0.15).
    target = fields(fields(fields(scene[1])[2][0])[10][0])  # SceneUpdate.entities (2) -> .cylinders (10)
    position = fields(fields(target[1][0])[1][0])  # CylinderPrimitive.pose (1) -> Pose.position (1)
    assert tuple(position.get(k, [0.0])[0] for k in (1, 2, 3)) == pytest.approx(
        (target_pos(0.0)[0], target_pos(0.0)[1], 0.15))


def test_render_writes_the_mcap_and_a_failure_is_a_warning(run_dir: Path, monkeypatch) -> None:
    paths = render(run_dir, "paper", 1.5, 0.5)
    assert paths[-2] == run_dir / MCAP_FILE
    _, messages = read(run_dir / MCAP_FILE)
    world = next(d for t, _, _, d in messages if t == SCENE_TOPIC)
    n = len(load_scenario("paper").obstacles)
    assert f"obstacle/{n - 1}".encode() in world and f"obstacle/{n}".encode() not in world

    def broken(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr("gcs.report.write.write_mcap", broken)
    paths = render(run_dir, "paper", 1.5, 0.5)
    assert MCAP_FILE not in [p.name for p in paths] and paths[-1].name == "report.html"
    s = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert any(w.startswith(f"{MCAP_FILE} not written") and "disk full" in w for w in s["warnings"])
    assert "disk full" in (run_dir / "report.html").read_text()
