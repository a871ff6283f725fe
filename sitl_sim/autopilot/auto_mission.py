"""AUTO.MISSION and the uploaded geofence: what the vehicle does with the lists of the mission protocol.

``MissionFlight`` is mixed in first in ``sitl_sim.autopilot.Autopilot``. It owns
the vehicle's ``MissionProtocol`` (``sitl_sim.autopilot.mission``) and, over the
mode machine beside it:

- flies AUTO.MISSION (``_mission_guidance``): the current item's goal is flown
  by the mode machine's speed- and acceleration-limited reference;
- answers the commands that start, steer and pause a mission (DO_SET_MODE to
  AUTO.MISSION, MISSION_START, DO_SET_MISSION_CURRENT; pause is DO_SET_MODE to
  AUTO.LOITER, which the command handlers already take);
- streams MISSION_CURRENT (1 Hz and on change) and sends MISSION_ITEM_REACHED
  on arrival, repeated ten times at 1 Hz;
- enforces the uploaded geofence (``UploadedFence``) where the scenario's box
  is enforced (``_inside_fence``: arming, takeoff, land, reposition goals and
  mission items) and reacts to a breach in flight with ``GF_ACTION``.

Notes
-----
PX4 behaviour implemented here (navigator's mission and geofence):

- Items flown: NAV_WAYPOINT (param1 hold time s, param2 acceptance radius m, 0:
  ``NAV_ACC_RAD``; param4 yaw deg, NaN: keep), NAV_TAKEOFF, NAV_LAND (to the
  point at the current altitude, then down at ``MPC_LAND_SPEED``),
  NAV_RETURN_TO_LAUNCH (enters AUTO.RTL), NAV_LOITER_UNLIM (hold there until the
  mission is moved on), NAV_LOITER_TIME (param1 s), NAV_DELAY, DO_CHANGE_SPEED
  (param2 m/s, -1: default) and DO_JUMP (param1 target, param2 repeats); other
  accepted DO_ items (camera, gimbal, ROI) are passed over. An item is reached
  within its acceptance radius horizontally and ``NAV_MC_ALT_RAD`` vertically.
  Started on the ground, a mission first climbs to at least ``MIS_TAKEOFF_ALT``.
- A mission with an item outside the geofence (the scenario's box and the
  uploaded fence) is stored but rejected ("Mission: geofence violation for item
  N"), and AUTO.MISSION / MISSION_START are then DENIED, as PX4's feasibility
  check does; so are they without a mission.
- Pausing (AUTO.LOITER) keeps the current item; AUTO.MISSION again resumes it,
  flying to it anew. After the last item the vehicle holds there (or stays
  landed) in AUTO.MISSION, the mission COMPLETE; starting it again starts at item 0.
- MISSION_CURRENT: ``seq`` the current item, ``total`` the item count (65535
  without a mission), ``mission_state`` NOT_STARTED / ACTIVE / PAUSED / COMPLETE.
- Uploaded geofence: inside means inside at least one inclusion polygon or
  circle (when there are any) and outside every exclusion one; altitudes of
  fence items are not used. A breach in flight runs ``GF_ACTION`` once per
  breach: 0 none, 1 warning, 2 Hold, 3 Return, 4 (terminate) and 5 Land.
- Return (AUTO.RTL) flies to the closest safe point, horizontally, of home and the
  uploaded rally points inside the geofence, as PX4's default ``RTL_TYPE`` 0 does,
  at the altitude Return climbs to, then lands there.

Frames: item positions come through ``protocol.mavlink.mission.item_position_enu``
(WGS-84 to the fleet's ENU frame); everything here is ENU, m.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.frames import yaw_ned_to_enu
from protocol.mavlink import Px4AutoSubMode, Px4MainMode, mavlink, px4_mode_name
from protocol.mavlink.mission import MissionItem, item_position_enu
from sitl_sim.autopilot.base import (
    AutopilotBase,
    AutopilotConfig,
    FloatArray,
    SimSetpoint,
    VehicleSnapshot,
    tuple3,
)
from sitl_sim.autopilot.mission import MISSION_MESSAGES, MissionProtocol
from sitl_sim.autopilot.modes import LAND, Goal
from sitl_sim.params import PARAM_TYPE_INT32, PARAM_TYPE_REAL32, ParamSet, ParamSpec

__all__ = ["MISSION", "MISSION_PARAM_SPECS", "MissionFlight", "UploadedFence"]

M = mavlink

MISSION = (Px4MainMode.AUTO, Px4AutoSubMode.MISSION)

MISSION_PARAM_SPECS = (
    ParamSpec("NAV_ACC_RAD", PARAM_TYPE_REAL32, 2.0, 0.05, 200.0,
              "m: default acceptance radius of mission waypoints (PX4's default is 10 m, for larger worlds)"),
    ParamSpec("GF_ACTION", PARAM_TYPE_INT32, 2, 0, 5,
              "uploaded geofence breach: 0 none, 1 warning, 2 Hold, 3 Return, 4 terminate (as Land), 5 Land"),
)
"""The parameters of missions and the uploaded geofence, PX4's names."""

_POSITION_ITEMS = frozenset({
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT,
})
_HERE_ITEMS = frozenset({M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND})
_REACHED_REPEATS = 10
_CURRENT_PERIOD_S = 1.0
_UINT16_MAX = 0xFFFF


@dataclass
class UploadedFence:
    """The uploaded geofence in the fleet frame (ENU, m): polygons (N x 2 vertices) and circles."""

    inclusion_polygons: list[FloatArray] = field(default_factory=list)
    exclusion_polygons: list[FloatArray] = field(default_factory=list)
    inclusion_circles: list[tuple[FloatArray, float]] = field(default_factory=list)
    exclusion_circles: list[tuple[FloatArray, float]] = field(default_factory=list)

    @property
    def empty(self) -> bool:
        """True when nothing was uploaded (every point is inside)."""
        return not (self.inclusion_polygons or self.exclusion_polygons or self.inclusion_circles
                    or self.exclusion_circles)

    def contains(self, p: NDArray[np.float64]) -> bool:
        """True if ``p`` (ENU, m; only x and y are used) is inside the fence."""
        xy = np.asarray(p, dtype=float)[:2]
        inclusions = len(self.inclusion_polygons) + len(self.inclusion_circles)
        inside = any(_in_polygon(xy, v) for v in self.inclusion_polygons) or any(
            math.dist(xy, c) <= r for c, r in self.inclusion_circles)
        if inclusions and not inside:
            return False
        return not (any(_in_polygon(xy, v) for v in self.exclusion_polygons) or any(
            math.dist(xy, c) < r for c, r in self.exclusion_circles))


def _in_polygon(xy: FloatArray, v: FloatArray) -> bool:
    """Even-odd rule: True if ``xy`` lies inside the polygon with vertices ``v`` (N x 2)."""
    x, y = float(xy[0]), float(xy[1])
    inside = False
    n = len(v)
    for k in range(n):
        (x1, y1), (x2, y2) = v[k], v[(k + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


class MissionFlight(AutopilotBase):
    """Missions flown and the uploaded geofence enforced (see the module docstring).

    Mixed in before the mode machine, the command handlers and the telemetry
    builder, whose attributes annotated here it reads and whose transitions
    (``_set_mode``, ``_enter_hold``, ``_enter_rtl``, ``_enter_land``), reference
    (``_follow``) and replies (``_ack``) it uses.
    """

    mode: tuple[int, int]
    armed: bool
    _on_ground: bool
    _goal: Goal | None
    _hold_yaw: float

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self.missions = MissionProtocol(config.sysid, config.compid, self._notice, self._mission_changed,
                                        self._take_current)
        self.fence = UploadedFence()
        self._items: tuple[MissionItem, ...] = ()
        self._seq = 0
        self._active: int | None = None
        self._reached = -1
        self._reached_left = 0
        self._finished = False
        self._started = False
        self._invalid: str | None = None
        self._jumps: dict[int, int] = {}
        self._speed: float | None = None
        self._mis_phase = ""
        self._hold_until: float | None = None
        self._climb_then: tuple[FloatArray, float] = (self._home.copy(), math.nan)
        self._land_point: FloatArray = self._home[:2].copy()
        self._breached = False
        self._directed: list[tuple[Hashable, Any]] = []
        self._next_current = 0.0
        self._last_current: tuple[int, int, int] | None = None

    # ------------------------------------------------------------------ the hooks into the autopilot

    def handle(self, msg: Any, now_s: float, link: Hashable = None) -> list[Any]:
        """As ``CommandHandlers.handle``, plus the mission protocol and the mission commands.

        ``link`` names the link the message came on; retries of a transfer go back to it
        (``pop_directed``).
        """
        mtype = msg.get_type()
        if mtype in MISSION_MESSAGES:
            self._now = now_s
            self.counters.by_type[mtype] = self.counters.by_type.get(mtype, 0) + 1
            return self.missions.handle(msg, now_s, link)
        if mtype in ("COMMAND_LONG", "COMMAND_INT") and self._for_me(msg):  # type: ignore[attr-defined]
            replies = self._mission_command(msg, now_s)
            if replies is not None:
                return replies
        return super().handle(msg, now_s)  # type: ignore[misc]

    def pop_directed(self) -> list[tuple[Hashable, Any]]:
        """Messages for one link each since the last call: (the ``link`` given to ``handle``, message)."""
        out, self._directed = self._directed, []
        return out

    def _mission_tick(self, now_s: float, s: VehicleSnapshot) -> None:
        """Once per tick: transfer retries and time-outs, the fence breach check, MISSION_CURRENT."""
        self._directed.extend(self.missions.tick(now_s))
        self._check_breach(s)
        cur = (self._seq, self._mission_state(), len(self._items))
        if now_s >= self._next_current or cur != self._last_current:
            self._next_current = now_s + _CURRENT_PERIOD_S
            self._last_current = cur
            total = len(self._items) if self._items else _UINT16_MAX
            mode = 1 if self.mode == MISSION else 2
            self._outbox.append(M.MAVLink_mission_current_message(self._seq, total, cur[1], mode))
            if self._reached >= 0 and self._reached_left > 0:
                self._reached_left -= 1
                self._outbox.append(M.MAVLink_mission_item_reached_message(self._reached))

    def _inside_fence(self, p: NDArray[np.float64]) -> bool:
        return super()._inside_fence(p) and self.fence.contains(p)

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if self.armed and self.mode == MISSION:
            return self._mission_guidance(s, dt)
        return super()._guidance(s, dt)  # type: ignore[misc]

    def _enter_rtl(self, reason: str) -> None:
        super()._enter_rtl(reason)  # type: ignore[misc]
        goal = self._goal
        if goal is None:
            return
        pos = self._pos_now()
        best = self._home[:2]
        for it in self.missions.stored[M.MAV_MISSION_TYPE_RALLY]:
            p = self._enu(it)
            p[2] = goal.pos_enu[2]
            if self._inside_fence(p) and np.hypot(*(p[:2] - pos[:2])) < np.hypot(*(best - pos[:2])):
                best = p[:2]
        self._goal = Goal(np.array([best[0], best[1], goal.pos_enu[2]]), goal.speed_xy, goal.speed_z,
                          goal.yaw_enu)

    def _landed_state(self) -> int:
        if self.mode == MISSION and self._mis_phase == "descend" and not self._on_ground:
            return int(M.MAV_LANDED_STATE_LANDING)
        return int(super()._landed_state())  # type: ignore[misc]

    # ------------------------------------------------------------------ lists changed

    def _mission_changed(self, mission_type: int) -> None:
        if mission_type == M.MAV_MISSION_TYPE_FENCE:
            self.fence = self._build_fence(self.missions.stored[mission_type])
            self._breached = False
        elif mission_type == M.MAV_MISSION_TYPE_MISSION:
            self._items = self.missions.stored[mission_type]
            first = self.missions.uploaded_current
            self._restart(first if 0 <= first < len(self._items) else 0)
            self.missions.uploaded_current = -1
        else:
            return
        self._invalid = self._feasibility()
        if self._invalid is not None:
            self.notify(f"Mission: {self._invalid}", M.MAV_SEVERITY_CRITICAL)
        if self.mode == MISSION and (not self._items or self._invalid is not None):
            self._enter_hold("mission changed")  # type: ignore[attr-defined]

    def _restart(self, seq: int) -> None:
        self._seq = seq
        self.missions.current_seq = seq
        self._active = None
        self._mis_phase = ""
        self._reached = -1
        self._reached_left = 0
        self._finished = False
        self._started = False
        self._speed = None
        self._jumps = {k: int(it.param2) for k, it in enumerate(self._items)
                       if it.command == M.MAV_CMD_DO_JUMP}

    def _build_fence(self, items: tuple[MissionItem, ...]) -> UploadedFence:
        f = UploadedFence()
        k = 0
        while k < len(items):
            it = items[k]
            xy = self._enu(it)[:2]
            if it.command in (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                              M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
                n = int(it.param1 + 0.5)
                poly = np.array([self._enu(v)[:2] for v in items[k:k + n]])
                (f.inclusion_polygons if it.command == M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
                 else f.exclusion_polygons).append(poly)
                k += n
                continue
            if it.command == M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION:
                f.inclusion_circles.append((xy, float(it.param1)))
            elif it.command == M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION:
                f.exclusion_circles.append((xy, float(it.param1)))
            k += 1
        return f

    def _feasibility(self) -> str | None:
        """Why the stored mission cannot be flown (an item outside the geofence, a bad jump), or None."""
        n = len(self._items)
        for it in self._items:
            if it.command == M.MAV_CMD_DO_JUMP and not 0 <= it.param1 < n:
                return f"jump target {it.param1:g} of item {it.seq} not in the mission"
            if it.command not in _POSITION_ITEMS or not it.is_global:
                continue
            p = self._enu(it)
            if it.command in _HERE_ITEMS and it.x == 0 and it.y == 0:
                p[:2] = self._home[:2]
            if it.command == M.MAV_CMD_NAV_LAND:
                p[2] = self._home[2]
            if not self._inside_fence(p):
                return f"geofence violation for item {it.seq}"
        return None

    def _take_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self._items):
            return False
        keep = self._started
        self._restart(seq)
        self._started = keep
        return True

    def _enu(self, item: MissionItem) -> FloatArray:
        return item_position_enu(item, self.cfg.origin, self._home_lla[2])

    # ------------------------------------------------------------------ commands

    def _mission_command(self, msg: Any, now: float) -> list[Any] | None:
        cmd = int(msg.command)
        p = [float(msg.param1), float(msg.param2), float(msg.param3)]
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p) or (int(p[1]), int(p[2])) != MISSION:
                return None
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return None
            result, why = self._start("set mode", None)
        elif cmd == M.MAV_CMD_MISSION_START:
            first = int(p[0]) if math.isfinite(p[0]) and p[0] >= 0 else None
            result, why = self._start("mission start", first)
        elif cmd == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            result, why = self._set_current_cmd(p)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE and p[0] == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            self.counters.commands += 1
            self._last_current = None
            return [self._ack(msg, cmd, M.MAV_RESULT_ACCEPTED)]  # type: ignore[attr-defined]
        else:
            return None
        self.counters.commands += 1
        return [self._ack(msg, cmd, result, why)]  # type: ignore[attr-defined]

    def _start(self, reason: str, first: int | None) -> tuple[int, str | None]:
        name = px4_mode_name(*MISSION)
        if not self._items:
            return M.MAV_RESULT_DENIED, f"Mode {name} denied: no mission"
        if self._invalid is not None:
            return M.MAV_RESULT_DENIED, f"Mode {name} denied: {self._invalid}"
        if first is not None:
            if first >= len(self._items):
                return M.MAV_RESULT_DENIED, f"Mission start denied: item {first} not in the mission"
            self._restart(first)
        elif self._finished:
            self._restart(0)
        if self.mode != MISSION:
            self._set_mode(MISSION, reason)  # type: ignore[attr-defined]
        self._active = None
        self._mis_phase = ""
        return M.MAV_RESULT_ACCEPTED, None

    def _set_current_cmd(self, p: list[float]) -> tuple[int, str | None]:
        if not (math.isfinite(p[0]) and p[0] == int(p[0])) or not self._take_current(int(p[0])):
            return M.MAV_RESULT_DENIED, f"Set mission current: item {p[0]:g} not in the mission"
        return M.MAV_RESULT_ACCEPTED, None

    # ------------------------------------------------------------------ flying the mission

    def _mission_state(self) -> int:
        if not self._items:
            return int(M.MISSION_STATE_NO_MISSION)
        if self._finished:
            return int(M.MISSION_STATE_COMPLETE)
        if not self._started:
            return int(M.MISSION_STATE_NOT_STARTED)
        return int(M.MISSION_STATE_ACTIVE if self.mode == MISSION else M.MISSION_STATE_PAUSED)

    def _mission_guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        self._started = True
        if self._mis_phase == "descend":
            return self._descend(self._items[self._seq], s)
        if self._finished or self._seq >= len(self._items):
            self._finished = True
            return self._fly_goal(s, dt)
        for _ in range(len(self._items) + 1):
            if self._active == self._seq:
                break
            if not self._begin_item(self._items[self._seq], s):
                break
        if self._finished:
            return self._fly_goal(s, dt)
        item = self._items[self._seq]
        sp = self._fly_goal(s, dt)
        self._check_arrival(item, s)
        return sp

    def _fly_goal(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if self._goal is None:
            self._goal = Goal(np.array(s.pos_enu, dtype=float), self._cruise(),
                              self._p("MPC_Z_VEL_MAX_UP"), self._hold_yaw)
        goal = self._goal
        ref, vel, acc = self._follow(goal, s, dt)  # type: ignore[attr-defined]
        return SimSetpoint(tuple3(ref), tuple3(vel), tuple3(acc), goal.yaw_enu)

    def _cruise(self) -> float:
        return self._speed if self._speed is not None else self._p("MPC_XY_CRUISE")

    def _begin_item(self, item: MissionItem, s: VehicleSnapshot) -> bool:
        """Set up the current item; False when it was done at once (the next is current now)."""
        self._active = self._seq
        self._hold_until = None
        self._mis_phase = "fly"
        cmd = item.command
        if cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(item.param2) and item.param2 > 0:
                self._speed = min(item.param2, self._p("MPC_XY_VEL_MAX"))
            elif item.param2 == -1:
                self._speed = None
            return self._advance(s, reached=False)
        if cmd == M.MAV_CMD_DO_JUMP:
            left = self._jumps.get(self._seq, 0)
            if left != 0:
                self._jumps[self._seq] = left - 1 if left > 0 else left
                self._seq = int(item.param1)
                self.missions.current_seq = self._seq
                self._active = None
                return False
            return self._advance(s, reached=False)
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._advance(s, reached=True)
            self._finished = True
            self._enter_rtl("mission RTL")  # type: ignore[attr-defined]
            return True
        if cmd == M.MAV_CMD_NAV_DELAY:
            self._mis_phase = "wait"
            delay = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
            self._hold_until = self._now + delay
            self._goal = Goal(np.array(s.pos_enu, dtype=float), self._cruise(), self._p("MPC_Z_VEL_MAX_UP"),
                              self._hold_yaw)
            return True
        if cmd not in _POSITION_ITEMS or not item.is_global:
            return self._advance(s, reached=False)
        target = self._enu(item)
        pos = np.asarray(s.pos_enu, dtype=float)
        if cmd in _HERE_ITEMS and item.x == 0 and item.y == 0:
            target[:2] = pos[:2]
        if cmd == M.MAV_CMD_NAV_LAND:
            target[2] = pos[2]
        yaw = self._hold_yaw
        if math.isfinite(item.param4) and cmd != M.MAV_CMD_NAV_LOITER_TIME:
            yaw = float(yaw_ned_to_enu(math.radians(item.param4)))
        if self._on_ground and cmd != M.MAV_CMD_NAV_TAKEOFF:
            # Started on the ground: climb first, as PX4 inserts a takeoff.
            self._mis_phase = "climb"
            z = max(float(target[2]), float(self._home[2]) + self._p("MIS_TAKEOFF_ALT"))
            self._goal = Goal(np.array([pos[0], pos[1], z]), self._cruise(), self._p("MPC_TKO_SPEED"), yaw)
            self._climb_then = (target, yaw)
            return True
        speed_z = self._p("MPC_TKO_SPEED") if cmd == M.MAV_CMD_NAV_TAKEOFF else self._p("MPC_Z_VEL_MAX_UP")
        self._goal = Goal(target, self._cruise(), speed_z, yaw)
        return True

    def _check_arrival(self, item: MissionItem, s: VehicleSnapshot) -> None:
        goal = self._goal
        if goal is None:
            return
        pos = np.asarray(s.pos_enu, dtype=float)
        if self._mis_phase == "wait":
            if self._hold_until is not None and self._now >= self._hold_until:
                self._advance(s, reached=False)
            return
        d = pos - goal.pos_enu
        acc_rad = self._p("NAV_ACC_RAD")
        if item.command == M.MAV_CMD_NAV_WAYPOINT and math.isfinite(item.param2) and item.param2 > 0:
            acc_rad = item.param2
        if self._mis_phase in ("climb",) or item.command in (M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND):
            acc_rad = min(acc_rad, self._p("NAV_ACC_RAD"))
        there = math.hypot(d[0], d[1]) <= acc_rad and abs(d[2]) <= self._p("NAV_MC_ALT_RAD")
        if self._mis_phase == "climb":
            if abs(d[2]) <= self._p("NAV_MC_ALT_RAD"):
                target, yaw = self._climb_then
                self._mis_phase = "fly"
                self._goal = Goal(target, self._cruise(), self._p("MPC_Z_VEL_MAX_UP"), yaw)
            return
        if self._mis_phase == "hold":
            if self._hold_until is not None and self._now >= self._hold_until:
                self._advance(s, reached=False)
            return
        if not there:
            return
        cmd = item.command
        if cmd == M.MAV_CMD_NAV_LAND:
            self._mis_phase = "descend"
            self._land_point = goal.pos_enu[:2].copy()
            return
        self._report_reached(self._seq)
        if cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            self._mis_phase = "loiter"
            return
        wait = item.param1 if cmd in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME) else 0.0
        if math.isfinite(wait) and wait > 0:
            self._mis_phase = "hold"
            self._hold_until = self._now + wait
            return
        self._advance(s, reached=False)

    def _descend(self, item: MissionItem, s: VehicleSnapshot) -> SimSetpoint:
        nan = math.nan
        xy = self._land_point
        if self._on_ground and not self._finished:
            self._report_reached(self._seq)
            self._advance(s, reached=False)
        return SimSetpoint((float(xy[0]), float(xy[1]), nan), (0.0, 0.0, -self._p("MPC_LAND_SPEED")),
                           (nan, nan, nan), self._goal.yaw_enu if self._goal is not None else self._hold_yaw)

    def _advance(self, s: VehicleSnapshot, reached: bool) -> bool:
        """Make the next item current (or finish); False, as the current item was done at once."""
        if reached:
            self._report_reached(self._seq)
        if self._seq + 1 >= len(self._items):
            self._finished = True
            if self._mis_phase != "descend":
                self._mis_phase = "done"
            return False
        self._seq += 1
        self.missions.current_seq = self._seq
        self._active = None
        return False

    def _report_reached(self, seq: int) -> None:
        self._reached = seq
        self._reached_left = _REACHED_REPEATS
        self._outbox.append(M.MAVLink_mission_item_reached_message(seq))

    # ------------------------------------------------------------------ the uploaded fence in flight

    def _check_breach(self, s: VehicleSnapshot) -> None:
        if self.fence.empty or not self.armed or self._on_ground:
            self._breached = False
            return
        inside = self.fence.contains(np.asarray(s.pos_enu, dtype=float))
        if inside or self._breached:
            self._breached = not inside
            return
        self._breached = True
        action = self.params.get_int("GF_ACTION")
        self.counters.failsafes += action >= 2
        names = {0: "none", 1: "warning", 2: "Hold", 3: "Return", 4: "Land (terminate)", 5: "Land"}
        self.notify(f"Geofence breached (uploaded fence), GF_ACTION {names[action]}", M.MAV_SEVERITY_CRITICAL)
        if action == 2:
            self._enter_hold("geofence breach")  # type: ignore[attr-defined]
        elif action == 3:
            self._enter_rtl("geofence breach")  # type: ignore[attr-defined]
        elif action in (4, 5) and self.mode != LAND:
            self._enter_land("geofence breach")  # type: ignore[attr-defined]

