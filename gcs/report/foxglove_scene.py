"""Foxglove's view of a fleet: channel schemas, frames and scene entities, for files and live.

What ``telemetry.mcap`` (``gcs.report.mcap``) and the live Foxglove WebSocket server
(``gcs.dashboard.foxglove_ws``) both send, built in one place so that a recorded run and a
live one look the same in Foxglove:

- a JSON schema per Zenoh key (``key_schema``): ``msgspec.json.schema`` of the key's
  ``protocol.topics`` struct, titled ``radswarm.<Struct>``; ``{"alive": bool}``
  (``radswarm.Liveliness``) for a liveliness key; none for a key of no known kind;
- the transform ``map`` to ``uav<sysid>`` (``vehicle_transform``), ENU metres: Foxglove's 3D
  panel takes z up, so no conversion is made;
- the ``foxglove.SceneUpdate`` entities: obstacles in ``map``, one marker per vehicle locked
  to its frame, the target and the formation goals (each id replaces its last version).

Every time is an integer of nanoseconds since the Unix epoch.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import msgspec
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    Pose,
    Quaternion,
    SceneEntity,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from protocol.topics import payload_kind
from protocol.world import Box, Cylinder, Scenario, Sphere

__all__ = ["LIVELINESS_SCHEMA", "MAP_FRAME", "SCENE_TOPIC", "TF_TOPIC", "formation_entity", "key_schema",
           "obstacle_entities", "payload_schema", "stamp", "target_entity", "vehicle_entity",
           "vehicle_frame", "vehicle_transform"]

MAP_FRAME = "map"
"""The fixed frame: the fleet frame, ENU metres."""
TF_TOPIC = "/tf"
"""The ``foxglove.FrameTransforms`` topic."""
SCENE_TOPIC = "/scene"
"""The ``foxglove.SceneUpdate`` topic."""
LIVELINESS_SCHEMA: dict[str, Any] = {
    "title": "radswarm.Liveliness", "type": "object",
    "properties": {"alive": {"type": "boolean"}}, "required": ["alive"]}
"""The schema of a liveliness key's messages, ``{"alive": bool}``."""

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


def key_schema(key: str, fleet: str, liveliness: bool = False) -> dict[str, Any] | None:
    """The JSON schema of ``key``'s channel: its struct's, ``LIVELINESS_SCHEMA``, or None (no known kind)."""
    if liveliness:
        return LIVELINESS_SCHEMA
    kind = payload_kind(key, fleet)
    return payload_schema(kind) if kind is not None else None


def stamp(ns: int) -> Timestamp:
    """``ns`` (nanoseconds since the epoch) as a Foxglove timestamp."""
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(p: Iterable[float]) -> Pose:
    x, y, z = (float(c) for c in p)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY)


def vehicle_transform(sysid: int, pos_enu: Sequence[float], ts: Timestamp,
                      yaw_enu: float | None = None) -> FrameTransform:
    """``map`` to ``uav<sysid>`` at ``pos_enu``, rotated by ``yaw_enu`` (rad, about z up) if given."""
    rotation = _IDENTITY if yaw_enu is None else Quaternion(
        x=0.0, y=0.0, z=math.sin(yaw_enu / 2.0), w=math.cos(yaw_enu / 2.0))
    return FrameTransform(timestamp=ts, parent_frame_id=MAP_FRAME, child_frame_id=vehicle_frame(sysid),
                          translation=Vector3(x=float(pos_enu[0]), y=float(pos_enu[1]), z=float(pos_enu[2])),
                          rotation=rotation)


def _obstacle_entity(i: int, o: Any, ts: Timestamp) -> SceneEntity:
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
    return SceneEntity(timestamp=ts, frame_id=MAP_FRAME, id=f"obstacle/{i}", **kw)


def obstacle_entities(scenario: Scenario | None, ts: Timestamp) -> list[SceneEntity]:
    """The scenario's obstacles (``obstacle/<i>``) in ``map``; none without a scenario."""
    return [_obstacle_entity(i, o, ts) for i, o in enumerate(scenario.obstacles if scenario else [])]


def vehicle_entity(sysid: int, ts: Timestamp) -> SceneEntity:
    """A vehicle's marker and label (``vehicle/<sysid>``), locked to its frame ``uav<sysid>``."""
    r, g, b = _PALETTE[(sysid - 1) % len(_PALETTE)]
    color = Color(r=r, g=g, b=b, a=1.0)
    return SceneEntity(
        timestamp=ts, frame_id=vehicle_frame(sysid), id=f"vehicle/{sysid}", frame_locked=True,
        spheres=[SpherePrimitive(pose=_pose((0, 0, 0)), size=Vector3(x=0.4, y=0.4, z=0.15), color=color)],
        texts=[TextPrimitive(pose=_pose((0, 0, 0.4)), billboard=True, font_size=14.0, scale_invariant=True,
                             color=color, text=f"MAV {sysid}")])


def target_entity(pos_enu: Sequence[float], ts: Timestamp) -> SceneEntity:
    """The target (``target``) at ``pos_enu`` in ``map``: a short cylinder standing on that point."""
    x, y, z = (float(c) for c in pos_enu)
    return SceneEntity(timestamp=ts, frame_id=MAP_FRAME, id="target",
                       cylinders=[CylinderPrimitive(pose=_pose((x, y, z + 0.15)),
                                                    size=Vector3(x=0.4, y=0.4, z=0.3), bottom_scale=1.0,
                                                    top_scale=1.0, color=_TARGET)])


def formation_entity(sysids: Sequence[int], goals_enu: Sequence[Sequence[float]],
                     ts: Timestamp) -> SceneEntity:
    """The formation goals (``formation``) in ``map``, each labelled with the vehicle it is assigned to."""
    return SceneEntity(
        timestamp=ts, frame_id=MAP_FRAME, id="formation",
        spheres=[SpherePrimitive(pose=_pose(g), size=Vector3(x=0.3, y=0.3, z=0.3), color=_GOAL)
                 for g in goals_enu],
        texts=[TextPrimitive(pose=_pose((g[0], g[1], g[2] + 0.3)), billboard=True, font_size=12.0,
                             scale_invariant=True, color=_GOAL, text=f"goal {s}")
               for s, g in zip(sysids, goals_enu, strict=False)])
