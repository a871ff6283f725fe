"""``telemetry.mcap``: a run directory as one MCAP file for Foxglove (or Lichtblick, rerun).

``write_mcap`` converts what a run directory holds into ``MCAP_FILE`` (with ``foxglove-sdk``):

- one JSON channel per Zenoh key of ``zenoh.jsonl`` (topic = the key, e.g.
  ``radswarm/<fleet>/vehicle/1/state``), each payload as recorded, log time the recorder's
  receive time ``t``; its JSON schema is ``msgspec.json.schema`` of the key's
  ``protocol.topics`` struct (schema name ``radswarm.<Struct>``, encoding ``jsonschema``; a
  key of no known kind gets an empty schema). Liveliness keys (``alive/<node>``) carry
  ``{"alive": bool}`` (``radswarm.Liveliness``). Malformed and deleted samples are left out.
- ``/tf``, ``foxglove.FrameTransforms``: frame ``map`` to ``uav<sysid>`` at every position
  of each vehicle's tlog, as ``gcs.report.load`` reconstructs them (LOCAL_POSITION_NED in
  ENU, on the receive clock); the rotation is the identity (the series holds no attitude).
- ``/scene``, ``foxglove.SceneUpdate``: at the first sample, the scenario's obstacles
  (``protocol.world`` Box, Cylinder, Sphere) in ``map`` and one marker per vehicle locked to
  its ``uav<sysid>`` frame; then the target at each track sample (``target``) and the
  formation goals at each ``formation`` sample (``formation``), each replacing the last.

Frames and time: ``map`` is the fleet frame, ENU (x east, y north, z up, metres), the frame
of every position in the run (Foxglove's 3D panel takes z up, so no conversion is made).
Every time is an integer of nanoseconds since the Unix epoch on the recording machine's
receive clock, as ``gcs.report.load``'s series are (log time = publish time = that).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import foxglove
import msgspec
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from gcs.report.load import RunData, _record_decoder, load_run
from gcs.rundir import ZENOH_LOG
from protocol.topics import DecodeError, Formation, decode, payload_kind
from protocol.world import Box, Cylinder, Scenario, Sphere

__all__ = ["MAP_FRAME", "MCAP_FILE", "SCENE_TOPIC", "TF_TOPIC", "payload_schema", "vehicle_frame",
           "write_mcap"]

MCAP_FILE = "telemetry.mcap"
"""File name of the MCAP inside a run directory."""
MAP_FRAME = "map"
"""The fixed frame: the fleet frame, ENU metres."""
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"

_LIVELINESS_SCHEMA: dict[str, Any] = {
    "title": "radswarm.Liveliness", "type": "object",
    "properties": {"alive": {"type": "boolean"}}, "required": ["alive"]}
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_OBSTACLE = Color(r=0.55, g=0.55, b=0.6, a=0.8)
_TARGET = Color(r=0.0, g=0.0, b=0.0, a=1.0)
_GOAL = Color(r=0.2, g=0.7, b=0.2, a=0.6)
_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]


def vehicle_frame(sysid: int) -> str:
    """Frame id of a vehicle: ``uav<sysid>``."""
    return f"uav{int(sysid)}"


def payload_schema(kind: type) -> dict[str, Any]:
    """The JSON schema of a ``protocol.topics`` payload struct, self-contained, titled ``radswarm.<Name>``."""
    s = msgspec.json.schema(kind)
    defs = dict(s.get("$defs", {}))
    ref = s.get("$ref", "")
    top = defs.pop(ref.rsplit("/", 1)[-1], None) if ref.startswith("#/$defs/") else None
    out = dict(top) if top is not None else {k: v for k, v in s.items() if k != "$defs"}
    if defs:
        out["$defs"] = defs
    out["title"] = f"radswarm.{kind.__name__}"
    return out


def _ns(t_s: float) -> int:
    return round(t_s * 1e9)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(p: Iterable[float]) -> Pose:
    x, y, z = (float(c) for c in p)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY)


def _obstacle_entity(i: int, o: Any, stamp: Timestamp) -> SceneEntity:
    pose = _pose(o.center)
    kw: dict[str, Any] = {}
    if isinstance(o, Box):
        kw["cubes"] = [CubePrimitive(pose=pose, size=Vector3(x=o.size[0], y=o.size[1], z=o.size[2]),
                                     color=_OBSTACLE)]
    elif isinstance(o, Cylinder):
        kw["cylinders"] = [CylinderPrimitive(pose=pose, size=Vector3(x=2 * o.radius, y=2 * o.radius,
                                                                     z=o.height),
                                             bottom_scale=1.0, top_scale=1.0, color=_OBSTACLE)]
    elif isinstance(o, Sphere):
        d = 2 * o.radius
        kw["spheres"] = [SpherePrimitive(pose=pose, size=Vector3(x=d, y=d, z=d), color=_OBSTACLE)]
    return SceneEntity(timestamp=stamp, frame_id=MAP_FRAME, id=f"obstacle/{i}", **kw)


def _vehicle_entity(sysid: int, stamp: Timestamp) -> SceneEntity:
    r, g, b = _PALETTE[(sysid - 1) % len(_PALETTE)]
    color = Color(r=r, g=g, b=b, a=1.0)
    return SceneEntity(
        timestamp=stamp, frame_id=vehicle_frame(sysid), id=f"vehicle/{sysid}", frame_locked=True,
        spheres=[SpherePrimitive(pose=_pose((0, 0, 0)), size=Vector3(x=0.4, y=0.4, z=0.15), color=color)],
        texts=[TextPrimitive(pose=_pose((0, 0, 0.4)), billboard=True, font_size=14.0, scale_invariant=True,
                             color=color, text=f"MAV {sysid}")])


def _records(run: RunData) -> list[Any]:
    prefix = f"radswarm/{run.fleet}/"
    out = []
    for line in (run.directory / ZENOH_LOG).read_bytes().splitlines():
        try:
            r = _record_decoder.decode(line)
        except msgspec.DecodeError:
            continue  # load_run warned of it
        if r.key.startswith(prefix) and r.error is None and not r.deleted and (r.alive is not None
                                                                                or len(r.payload)):
            out.append(r)
    return out


def write_mcap(directory: str | Path, scenario: Scenario | None = None, *, run: RunData | None = None,
               fleet: str | None = None) -> Path:
    """Write ``telemetry.mcap`` of a run directory (module docstring: what it holds); return its path.

    Parameters
    ----------
    directory : str or Path
        The run directory (tlogs and ``zenoh.jsonl``).
    scenario : Scenario, optional
        The world flown, for the obstacles; none drawn without it.
    run : RunData, optional
        The directory already loaded by ``load_run`` (else it is loaded here, with ``fleet``).
    fleet : str, optional
        See ``load_run``.

    Raises
    ------
    RunDataError
        As ``load_run``. The file is written under a temporary name and renamed, so a failure
        leaves any earlier ``telemetry.mcap`` as it was.
    """
    d = Path(directory)
    if run is None:
        run = load_run(d, fleet)
    records = _records(run)
    events: list[tuple[int, int, Any, Any]] = []  # (log time ns, order, channel, message)

    def add(ns: int, channel: Any, msg: Any) -> None:
        events.append((ns, len(events), channel, msg))

    target = d / MCAP_FILE
    tmp = d / f".{MCAP_FILE}.tmp"
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx)
    try:
        channels: dict[str, foxglove.Channel] = {}
        for r in records:
            ch = channels.get(r.key)
            if ch is None:
                kind = payload_kind(r.key, run.fleet or "")
                schema = _LIVELINESS_SCHEMA if r.alive is not None else \
                    payload_schema(kind) if kind is not None else None
                ch = channels[r.key] = foxglove.Channel(r.key, schema=schema, message_encoding="json",
                                                        context=ctx)
            add(_ns(r.t), ch, json.dumps({"alive": r.alive}).encode() if r.alive is not None
                else bytes(r.payload))

        tf = FrameTransformsChannel(TF_TOPIC, context=ctx)
        by_time: dict[int, list[FrameTransform]] = {}
        for sysid in run.sysids:
            v = run.vehicles[sysid]
            for t, p in zip(v.t_s.tolist(), v.pos_enu_m.tolist(), strict=True):
                ns = _ns(t)
                by_time.setdefault(ns, []).append(FrameTransform(
                    timestamp=_stamp(ns), parent_frame_id=MAP_FRAME, child_frame_id=vehicle_frame(sysid),
                    translation=Vector3(x=p[0], y=p[1], z=p[2]), rotation=_IDENTITY))
        for ns, transforms in by_time.items():
            add(ns, tf, FrameTransforms(transforms=transforms))

        scene = SceneUpdateChannel(SCENE_TOPIC, context=ctx)
        for t, p in zip(run.target.t_s.tolist(), run.target.pos_enu_m.tolist(), strict=True):
            ns = _ns(t)
            add(ns, scene, SceneUpdate(entities=[SceneEntity(
                timestamp=_stamp(ns), frame_id=MAP_FRAME, id="target",
                cylinders=[CylinderPrimitive(pose=_pose((p[0], p[1], p[2] + 0.15)),
                                             size=Vector3(x=0.4, y=0.4, z=0.3), bottom_scale=1.0,
                                             top_scale=1.0, color=_TARGET)])]))
        for r in records:
            if r.alive is None and payload_kind(r.key, run.fleet or "") is Formation:
                f = decode(r.payload, Formation)
                if isinstance(f, DecodeError):
                    continue
                ns = _ns(r.t)
                add(ns, scene, SceneUpdate(entities=[SceneEntity(
                    timestamp=_stamp(ns), frame_id=MAP_FRAME, id="formation",
                    spheres=[SpherePrimitive(pose=_pose(g), size=Vector3(x=0.3, y=0.3, z=0.3), color=_GOAL)
                             for g in f.goals_enu],
                    texts=[TextPrimitive(pose=_pose((g[0], g[1], g[2] + 0.3)), billboard=True, font_size=12.0,
                                         scale_invariant=True, color=_GOAL, text=f"goal {s}")
                           for s, g in zip(f.sysids, f.goals_enu, strict=False)])]))

        first = min((e[0] for e in events), default=_ns(run.t0_s))
        stamp = _stamp(first)
        world = [_obstacle_entity(i, o, stamp) for i, o in enumerate(scenario.obstacles if scenario else [])]
        world += [_vehicle_entity(s, stamp) for s in run.sysids if run.vehicles[s].t_s.size]
        events.append((first, -1, scene, SceneUpdate(entities=world)))  # before anything else at `first`

        events.sort(key=lambda e: (e[0], e[1]))
        for ns, _, ch, msg in events:
            ch.log(msg, log_time=ns)
        writer.close()
        os.replace(tmp, target)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return target
