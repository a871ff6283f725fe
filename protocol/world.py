"""The world and scenario file, shared by ``sitl_sim`` and ``gcs`` (one parser, here).

A scenario is a TOML file (ENU metres, radians, seconds)::

    name = "paper"

    [workspace]                 # the geofence: an axis-aligned box
    min = [-10.0, -10.0, 0.0]
    max = [10.0, 10.0, 10.0]

    [origin]                    # the fleet frame's origin (LOCAL_POSITION_NED zero)
    lat_deg = 47.397742
    lon_deg = 8.545594
    alt_m = 488.0

    [[obstacles]]               # kind = "box" | "cylinder" | "sphere"
    kind = "box"
    center = [0.0, 4.0, 1.55]   # box and cylinder: centre of the solid
    size = [1.6, 1.6, 3.0]

    spawns = [[-8.0, -3.0, 0.0], [-8.0, -1.0, 0.0], [-6.5, -2.0, 0.0]]

    [target]                    # a ground vehicle: unicycle phases, or waypoints
    start = [-7.0, 3.0]
    heading_rad = 0.785
    noise_pos_m = 0.0
    [[target.phases]]
    duration_s = 6.0
    speed_m_s = 1.1
    turn_rate_rad_s = -0.08

``load_scenario`` validates on load and raises ``ScenarioError`` naming the
file, the key, the value and the rule.
"""

from __future__ import annotations

import itertools
import math
from importlib import resources
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.frames import enu_to_ned, ned_to_geodetic

__all__ = [
    "MIN_SPAWN_SEPARATION_M",
    "Box",
    "Cylinder",
    "Obstacle",
    "Origin",
    "Scenario",
    "ScenarioError",
    "Sphere",
    "TargetPhase",
    "TargetSpec",
    "Workspace",
    "builtin_scenarios",
    "load_scenario",
    "parse_scenario",
    "signed_distance",
]

MIN_SPAWN_SEPARATION_M = 1.5

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]
Pos = Annotated[float, msgspec.Meta(gt=0)]
NonNegF = Annotated[float, msgspec.Meta(ge=0)]


class ScenarioError(ValueError):
    """A scenario file that does not parse or breaks a rule."""


class Sphere(msgspec.Struct, frozen=True, tag="sphere", tag_field="kind", forbid_unknown_fields=True):
    """Sphere obstacle; ``center`` (ENU, m) and ``radius`` (m)."""

    center: Vec3
    radius: Pos


class Cylinder(msgspec.Struct, frozen=True, tag="cylinder", tag_field="kind",
               forbid_unknown_fields=True):
    """Vertical cylinder; ``center`` is the centre of the solid, ``height`` its full height."""

    center: Vec3
    radius: Pos
    height: Pos


class Box(msgspec.Struct, frozen=True, tag="box", tag_field="kind", forbid_unknown_fields=True):
    """Axis-aligned box; ``center`` of the solid, ``size`` full extents (x, y, z)."""

    center: Vec3
    size: tuple[Pos, Pos, Pos]


Obstacle = Sphere | Cylinder | Box


class Workspace(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The geofence: an axis-aligned box from corner ``min`` to corner ``max`` (ENU, m)."""

    min: Vec3
    max: Vec3

    def contains(self, p: ArrayLike, margin: float = 0.0) -> bool:
        """True if point ``p`` (ENU, m) is inside the box shrunk by ``margin`` (m) on every side."""
        a = np.asarray(p, dtype=float)
        return bool(np.all(a >= np.add(self.min, margin)) and np.all(a <= np.subtract(self.max, margin)))

    def clamp(self, p: ArrayLike) -> NDArray[np.float64]:
        """Point ``p`` (ENU, m) with each coordinate clipped into the box."""
        return np.clip(np.asarray(p, dtype=float), self.min, self.max)


class Origin(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Geodetic origin of the fleet frame (LOCAL_POSITION_NED zero): lat, lon (deg), altitude (m)."""

    lat_deg: Annotated[float, msgspec.Meta(ge=-90, le=90)] = 47.397742
    lon_deg: Annotated[float, msgspec.Meta(ge=-180, le=180)] = 8.545594
    alt_m: float = 488.0

    def geodetic(self, pos_enu: ArrayLike) -> tuple[float, float, float]:
        """Latitude, longitude (deg) and altitude AMSL (m) of a fleet-frame point (ENU, m).

        PX4's projection about this origin (``protocol.frames.ned_to_geodetic``).
        """
        lla = ned_to_geodetic(enu_to_ned(pos_enu), self.lat_deg, self.lon_deg, self.alt_m)
        return float(lla[0]), float(lla[1]), float(lla[2])


class TargetPhase(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Constant speed (m/s) and turn rate (rad/s, counter-clockwise) for ``duration_s`` (inf: for ever)."""

    duration_s: Pos
    speed_m_s: NonNegF
    turn_rate_rad_s: float


class TargetSpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The moving target: unicycle ``phases`` from ``start``/``heading_rad``, or ``waypoints``.

    ``waypoints`` rows are ``[t_s, x_m, y_m]`` with increasing time, followed piecewise linearly.
    """

    start: Vec2 = (0.0, 0.0)
    heading_rad: float = 0.0
    phases: list[TargetPhase] = msgspec.field(default_factory=list)
    waypoints: list[Vec3] = msgspec.field(default_factory=list)
    noise_pos_m: NonNegF = 0.0
    noise_vel_m_s: NonNegF = 0.0


class Scenario(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A world (geofence, obstacles, origin), spawn points and a target path."""

    workspace: Workspace
    name: str = "unnamed"
    origin: Origin = Origin()
    obstacles: list[Obstacle] = msgspec.field(default_factory=list)
    spawns: list[Vec3] = msgspec.field(default_factory=list)
    target: TargetSpec = TargetSpec()

    def obstacle_distance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Smallest signed distance (m) from points (..., 3) to any obstacle; < 0 inside one."""
        p = np.asarray(points, dtype=float)
        if not self.obstacles:
            return np.full(p.shape[:-1], np.inf)
        return np.min([signed_distance(o, p) for o in self.obstacles], axis=0)


def signed_distance(obstacle: Obstacle, points: ArrayLike) -> NDArray[np.float64]:
    """Signed Euclidean distance (m) from points (..., 3) to an obstacle's surface; < 0 inside."""
    p = np.asarray(points, dtype=float) - np.asarray(obstacle.center)
    if isinstance(obstacle, Sphere):
        return np.linalg.norm(p, axis=-1) - obstacle.radius
    if isinstance(obstacle, Cylinder):
        q = np.stack(
            [np.linalg.norm(p[..., :2], axis=-1) - obstacle.radius,
             np.abs(p[..., 2]) - obstacle.height / 2], axis=-1)
    else:
        q = np.abs(p) - np.asarray(obstacle.size) / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return outside + inside


def _check(scn: Scenario, where: str) -> None:
    ws = scn.workspace

    def fail(key: str, value: object, rule: str) -> None:
        raise ScenarioError(f"{where}: {key} = {value!r}: {rule}")

    for i in range(3):
        if not ws.min[i] < ws.max[i]:
            fail("workspace.min/max", (ws.min, ws.max), "min must be below max on every axis")
    for i, o in enumerate(scn.obstacles):
        if not all(math.isfinite(c) for c in o.center):
            fail(f"obstacles[{i}].center", o.center, "must be finite")
    for i, s in enumerate(scn.spawns):
        if not ws.contains(s):
            fail(f"spawns[{i}]", list(s), "must lie inside the workspace")
        if scn.obstacle_distance(s) <= 0.0:
            fail(f"spawns[{i}]", list(s), "must not lie inside an obstacle")
        for j in range(i):
            d = math.dist(s, scn.spawns[j])
            if d < MIN_SPAWN_SEPARATION_M:
                fail(f"spawns[{i}]", list(s),
                     f"is {d:.2f} m from spawns[{j}]; spawn points must be at least "
                     f"{MIN_SPAWN_SEPARATION_M} m apart")
    t = scn.target
    if bool(t.phases) == bool(t.waypoints):
        fail("target", "phases/waypoints", "give exactly one of target.phases or target.waypoints")
    for i, ph in enumerate(t.phases[:-1]):
        if math.isinf(ph.duration_s):
            fail(f"target.phases[{i}].duration_s", ph.duration_s, "only the last phase may be inf")
    times = [w[0] for w in t.waypoints]
    if any(b <= a for a, b in itertools.pairwise(times)):
        fail("target.waypoints", times, "times must increase")
    start = (*t.start, 0.0) if t.phases else (t.waypoints[0][1], t.waypoints[0][2], 0.0)
    if not ws.contains(start):
        fail("target.start", list(start), "must lie inside the workspace")


def parse_scenario(text: str | bytes, where: str = "<scenario>") -> Scenario:
    """Parse and validate scenario TOML; ``where`` names the source in error messages."""
    try:
        scn = msgspec.toml.decode(text, type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
    _check(scn, where)
    return scn


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with radswarm (``paper``, ...)."""
    root = resources.files("protocol") / "worlds"
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path = "paper") -> Scenario:
    """Load a built-in scenario by name, or a scenario file by path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        try:
            text = p.read_bytes()
        except OSError as exc:
            raise ScenarioError(f"scenario file {str(p)!r} cannot be read: {exc.strerror}") from None
        return parse_scenario(text, str(p))
    name = str(name_or_path)
    res = resources.files("protocol") / "worlds" / f"{name}.toml"
    if not res.is_file():
        raise ScenarioError(
            f"unknown scenario {name!r}: not a file, and not one of {', '.join(builtin_scenarios())}"
        )
    return parse_scenario(res.read_bytes(), f"scenario {name!r}")
