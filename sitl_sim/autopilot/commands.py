"""The SITL autopilot's inbound side: commands, offboard setpoints, the parameter protocol.

``CommandHandlers.handle`` dispatches every message the vehicle accepts to its
handler, which returns the replies for the link the message came on:
COMMAND_LONG and COMMAND_INT (one handler per command, table ``_COMMANDS``),
the offboard setpoints (``sitl_sim.autopilot.offboard``'s handlers: checked and kept
for OFFBOARD) and PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET. The handlers request
the transitions of the mode machine (``sitl_sim.autopilot.modes``) and build
replies and stream changes with the telemetry builder
(``sitl_sim.autopilot.telemetry``), both mixed in beside them in
``sitl_sim.autopilot.Autopilot``.

Notes
-----
PX4 behaviour implemented here:

- COMMAND_LONG and COMMAND_INT answered by COMMAND_ACK; NaN parameters mean
  "unset / keep current", as PX4 (MAVSDK sends NaN in unused parameters);
  unknown commands get UNSUPPORTED; messages addressed to another system or
  component are ignored without an answer.
- Arming is refused in flight, in Land, outside the geofence and in OFFBOARD
  without a setpoint stream, unless forced (``FORCE_MAGIC``).
- DO_SET_MODE: modes that need RC are refused (AUTO.MISSION is ``auto_mission``'s); OFFBOARD is entered
  only while offboard setpoints of any kind stream (the last valid one at most
  ``COM_OF_LOSS_T`` s old), else TEMPORARILY_REJECTED.
- Discrete goals (takeoff altitude, land point, DO_REPOSITION) outside the
  geofence are refused with DENIED.
- Offboard setpoints (SET_POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_GLOBAL_INT,
  SET_ATTITUDE_TARGET): ``sitl_sim.autopilot.offboard``.
- Parameters: the fixed typed set of ``sitl_sim.params`` (PARAM_REQUEST_LIST,
  PARAM_REQUEST_READ by name or index, PARAM_SET echoed by PARAM_VALUE; a
  refused set echoes the unchanged value and explains in STATUSTEXT). A name or
  index it does not have is answered by PARAM_ERROR ``MAV_PARAM_ERROR_DOES_NOT_EXIST``
  addressed to the sender, as PX4 (MAVSDK fails the request at once with
  DoesNotExist instead of timing out).
- MAVFTP and the log protocol: ``sitl_sim.autopilot.services`` (NAKs, an empty log list).
- SET_MESSAGE_INTERVAL changes a stream's rate; REQUEST_MESSAGE,
  GET_HOME_POSITION, REQUEST_AUTOPILOT_CAPABILITIES and GET_MESSAGE_INTERVAL
  are answered after their ACK.
- TIMESYNC: a request (``tc1 = 0``) is answered with ``tc1`` = the time since
  boot in ns and the request's ``ts1`` (``protocol.mavlink.timesync_reply``);
  answers (``tc1 != 0``) are ignored.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.frames import geodetic_to_ned, ned_to_enu, yaw_ned_to_enu
from protocol.mavlink import (
    Px4MainMode,
    is_timesync_request,
    mavlink,
    px4_mode_name,
    timesync_reply,
)
from sitl_sim.autopilot.base import AutopilotBase
from sitl_sim.autopilot.modes import HOLD, LAND, OFFBOARD, RC_MODES, RTL, TAKEOFF, Goal, Offboard
from sitl_sim.autopilot.offboard import OffboardControl
from sitl_sim.autopilot.services import ServiceHandlers
from sitl_sim.autopilot.telemetry import ON_REQUEST_ONLY, default_interval_s
from sitl_sim.params import ParamSetError

__all__ = ["FORCE_MAGIC", "CommandHandlers"]

M = mavlink
FORCE_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 that forces arming/disarming past the checks (MAVLink spec)."""

_Result = tuple[int, str | None, list[Any]]
"""What a command handler returns: MAV_RESULT, the reason if refused, messages to send after the ACK."""


class CommandHandlers(AutopilotBase):
    """The handlers of every message the autopilot accepts (see the module docstring).

    Drives the mode machine and the telemetry builder mixed in beside it in
    ``sitl_sim.autopilot.Autopilot``: reads the attributes annotated here, calls
    the transitions (``_arm``, ``_set_mode``, ``_enter_hold``, ``_enter_takeoff``,
    ``_enter_land``, ``_enter_rtl``), ``_build`` and ``_set_interval``.
    """

    mode: tuple[int, int]
    armed: bool
    _on_ground: bool
    _offboard: Offboard
    _interval: dict[int, float]

    def handle(self, msg: Any, now_s: float) -> list[Any]:
        """Process one received message; returns the replies for the link it arrived on."""
        self._now = now_s
        mtype = msg.get_type()
        handler = _HANDLERS.get(mtype)
        if handler is None:
            self.counters.ignored += 1
            self.counters.by_type[mtype] = self.counters.by_type.get(mtype, 0) + 1
            return []
        if not self._for_me(msg):
            self.counters.foreign += 1
            return []
        return handler(self, msg, now_s)

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.cfg.sysid) and tc in (0, self.cfg.compid)

    # ------------------------------------------------------------------ the command protocol

    def _on_command_long(self, msg: Any, now: float) -> list[Any]:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        return self._command(msg, msg.command, [float(x) for x in p], now)

    def _on_command_int(self, msg: Any, now: float) -> list[Any]:
        # COMMAND_INT carries lat/lon as degE7 integers (0 and INT32_MAX mean "unset") and z by frame.
        def deg(v: int) -> float:
            return math.nan if v in (0, 0x7FFFFFFF) else v / 1e7

        z = float(msg.z)
        if msg.frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            z = z + self._home_lla[2]
        elif msg.frame not in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_MISSION) and (
                msg.command in (M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND)):
            return [self._ack(msg, msg.command, M.MAV_RESULT_DENIED,
                              f"COMMAND_INT {msg.command}: frame {msg.frame} not supported")]
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
             deg(msg.x), deg(msg.y), z]
        return self._command(msg, msg.command, p, now)

    def _ack(self, msg: Any, command: int, result: int, why: str | None = None) -> Any:
        if result != M.MAV_RESULT_ACCEPTED:
            self.counters.commands_denied += result != M.MAV_RESULT_UNSUPPORTED
            if why:
                self._notice(f"cmd{command}:{result}", why)
        return M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                             msg.get_srcComponent())

    def _command(self, msg: Any, cmd: int, p: list[float], now: float) -> list[Any]:
        self.counters.commands += 1
        handler = _COMMANDS.get(cmd)
        if handler is None:
            self.counters.commands_unsupported += 1
            return [self._ack(msg, cmd, M.MAV_RESULT_UNSUPPORTED)]
        result, why, extra = handler(self, p)
        return [self._ack(msg, cmd, result, why), *extra]

    # ------------------------------------------------------------------ commands

    def _cmd_arm(self, p: list[float]) -> _Result:
        force = p[1] == FORCE_MAGIC
        if p[0] not in (0.0, 1.0):
            return M.MAV_RESULT_DENIED, f"Arm/disarm: param1 {p[0]} is neither 0 nor 1", []
        if p[0] == 1.0:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED, None, []
            if not force:
                if not self._on_ground:
                    return M.MAV_RESULT_DENIED, "Arming denied: not landed", []
                if self.mode == LAND:
                    return M.MAV_RESULT_DENIED, "Arming denied: in Land mode", []
                if not self._inside_fence(self._pos_now()):
                    return M.MAV_RESULT_DENIED, "Arming denied: outside geofence", []
                if self.mode == OFFBOARD and self._now - self._offboard.t > self._p("COM_OF_LOSS_T"):
                    return M.MAV_RESULT_DENIED, "Arming denied: no offboard signal", []
            self._arm(True, "command")
            return M.MAV_RESULT_ACCEPTED, None, []
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED, None, []
        if not self._on_ground and not force:
            return M.MAV_RESULT_DENIED, "Disarming denied: not landed", []
        self._arm(False, "command")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _goal_from_global(self, lat: float, lon: float, alt: float) -> NDArray[np.float64]:
        """ENU goal from optional (NaN: keep current) lat/lon deg and AMSL altitude m; NaN if invalid."""
        pos = self._pos_now()
        o = self.cfg.origin
        if not (math.isnan(lat) or math.isnan(lon)):
            if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
                return np.full(3, math.nan)  # callers refuse a non-finite goal
            ned = geodetic_to_ned((lat, lon, o.alt_m), o.lat_deg, o.lon_deg, o.alt_m)
            pos[:2] = ned_to_enu(ned)[:2]
        if not math.isnan(alt):
            pos[2] = alt - o.alt_m
        return pos

    def _cmd_takeoff(self, p: list[float]) -> _Result:
        if not self._on_ground and self.mode == TAKEOFF:
            return M.MAV_RESULT_ACCEPTED, None, []
        alt = p[6] if not math.isnan(p[6]) else self._home_lla[2] + self._p("MIS_TAKEOFF_ALT")
        goal = self._goal_from_global(p[4], p[5], alt)
        if not self._inside_fence(goal):
            return M.MAV_RESULT_DENIED, "Takeoff denied: target outside geofence", []
        yaw = math.nan if not math.isfinite(p[3]) else float(yaw_ned_to_enu(math.radians(p[3])))
        self._enter_takeoff(float(goal[2]), goal[:2], yaw, "takeoff command")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_land(self, p: list[float]) -> _Result:
        goal = self._goal_from_global(p[4], p[5], math.nan)
        if not np.all(np.isfinite(goal[:2])) or not self._inside_fence(np.array([goal[0], goal[1], 0.0])):
            return M.MAV_RESULT_DENIED, "Land denied: landing point outside geofence", []
        self._enter_land("land command", xy=goal[:2])
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_rtl(self, p: list[float]) -> _Result:
        if not self.armed or self._on_ground:
            return M.MAV_RESULT_DENIED, "RTL denied: not flying", []
        self._enter_rtl("RTL command")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_reposition(self, p: list[float]) -> _Result:
        if not self.armed or self._on_ground:
            return M.MAV_RESULT_TEMPORARILY_REJECTED, "Reposition denied: not flying", []
        goal = self._goal_from_global(p[4], p[5], p[6])
        if not np.all(np.isfinite(goal)) or not self._inside_fence(goal):
            return M.MAV_RESULT_DENIED, "Reposition denied: target outside geofence", []
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0 else self._p("MPC_XY_CRUISE")
        yaw = self._yaw_now() if not math.isfinite(p[3]) else float(yaw_ned_to_enu(math.radians(p[3])))
        self._enter_hold("reposition", Goal(goal, min(speed, self._p("MPC_XY_VEL_MAX")),
                                            self._p("MPC_Z_VEL_MAX_UP"), yaw))
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_set_mode(self, p: list[float]) -> _Result:
        if not all(math.isfinite(x) for x in p[:3]):
            return M.MAV_RESULT_DENIED, "Set mode: base/main/sub mode must be given", []
        base, main, sub = int(p[0]), int(p[1]), int(p[2])
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_DENIED, "Set mode: only PX4 custom modes are supported", []
        mode = (main, sub if main == Px4MainMode.AUTO else 0)
        if mode == self.mode:
            return M.MAV_RESULT_ACCEPTED, None, []
        if main in RC_MODES:
            return M.MAV_RESULT_DENIED, f"Mode {px4_mode_name(main, sub)} denied: no RC", []
        if mode == HOLD:
            self._enter_hold("set mode")
        elif mode == OFFBOARD:
            if self._now - self._offboard.t > self._p("COM_OF_LOSS_T") or self._offboard.setpoint is None:
                return M.MAV_RESULT_TEMPORARILY_REJECTED, "Offboard denied: no setpoint stream", []
            self._set_mode(OFFBOARD, "set mode")
        elif mode == TAKEOFF:
            return self._cmd_takeoff([math.nan] * 7)
        elif mode == LAND:
            self._enter_land("set mode")
        elif mode == RTL:
            return self._cmd_rtl(p)
        else:
            return M.MAV_RESULT_DENIED, f"Mode {px4_mode_name(main, sub)} not available", []
        return M.MAV_RESULT_ACCEPTED, None, []

    def _stream_id(self, value: float) -> int | None:
        """A message id from a command parameter: an integer in 0..65535 (MESSAGE_INTERVAL), else None."""
        if not math.isfinite(value) or value != int(value) or not 0 <= value <= 0xFFFF:
            return None
        return int(value)

    def _cmd_request_message(self, p: list[float]) -> _Result:
        mid = self._stream_id(p[0])
        if mid is None or (mid not in self._interval and mid not in ON_REQUEST_ONLY):
            return M.MAV_RESULT_DENIED, f"Request message: id {p[0]} not supported", []
        return M.MAV_RESULT_ACCEPTED, None, [self._build(mid, self._now, None)]

    def _cmd_set_interval(self, p: list[float]) -> _Result:
        mid = self._stream_id(p[0])
        if mid is None or mid not in self._interval:
            return M.MAV_RESULT_DENIED, f"Message interval: id {p[0]} is not a stream", []
        us = p[1]
        if not math.isfinite(us) or us < -1:
            return M.MAV_RESULT_DENIED, f"Message interval: {us} us invalid", []
        if us == -1:
            self._set_interval(mid, math.inf)
        elif us == 0:
            self._set_interval(mid, default_interval_s(mid))
        else:
            self._set_interval(mid, us / 1e6)
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_get_interval(self, p: list[float]) -> _Result:
        mid = self._stream_id(p[0])
        if mid is None:
            return M.MAV_RESULT_DENIED, "Get message interval: id missing", []
        iv = self._interval.get(mid)
        us = 0 if iv is None else (-1 if not math.isfinite(iv) else round(iv * 1e6))
        return M.MAV_RESULT_ACCEPTED, None, [M.MAVLink_message_interval_message(mid, us)]

    def _cmd_home(self, p: list[float]) -> _Result:
        return M.MAV_RESULT_ACCEPTED, None, [self._build(M.MAVLINK_MSG_ID_HOME_POSITION, self._now, None)]

    def _cmd_capabilities(self, p: list[float]) -> _Result:
        if p[0] != 1.0:
            return M.MAV_RESULT_ACCEPTED, None, []
        return M.MAV_RESULT_ACCEPTED, None, [self._build(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, self._now, None)]

    # ------------------------------------------------------------------ clock synchronisation

    def _on_timesync(self, msg: Any, now: float) -> list[Any]:
        if not is_timesync_request(msg):
            self.counters.ignored += 1
            return []
        # At least 1 ns: tc1 = 0 would turn the answer into a request (at boot, now is 0).
        return [timesync_reply(msg, max(1, round(now * 1e9)))]

    # ------------------------------------------------------------------ the parameter protocol

    def _param_value(self, name_or_index: str | int) -> Any:
        pid, value, ptype, count, index = self.params.wire(name_or_index)
        return M.MAVLink_param_value_message(pid.encode(), value, ptype, count, index)

    def _on_param_list(self, msg: Any, now: float) -> list[Any]:
        return [self._param_value(k) for k in range(len(self.params))]

    def _param_error(self, msg: Any, name: str, index: int) -> Any:
        """PARAM_ERROR DOES_NOT_EXIST to the sender, by name (``index`` -1) or by index, as PX4."""
        self.counters.params_unknown += 1
        pid = name.encode("ascii", "replace")[:16] if index < 0 else b""
        return M.MAVLink_param_error_message(msg.get_srcSystem(), msg.get_srcComponent(), pid, index,
                                             M.MAV_PARAM_ERROR_DOES_NOT_EXIST)

    def _on_param_read(self, msg: Any, now: float) -> list[Any]:
        name = _param_name(msg.param_id)
        index = int(msg.param_index)
        try:
            if index >= 0:
                return [self._param_value(index)]
            return [self._param_value(name)]
        except (KeyError, IndexError):
            return [self._param_error(msg, name, max(index, -1))]

    def _on_param_set(self, msg: Any, now: float) -> list[Any]:
        name = _param_name(msg.param_id)
        if name not in self.params:
            self._notice("param-unknown", f"Param set refused: unknown parameter {name}")
            return [self._param_error(msg, name, -1)]
        try:
            self.params.set_from_wire(name, float(msg.param_value), int(msg.param_type))
        except ParamSetError as exc:
            self.counters.params_refused += 1
            self._notice(f"param-refused:{self.params.index(name)}", f"Param set refused: {exc}")
        return [self._param_value(name)]


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\0")


_HANDLERS = {
    "COMMAND_LONG": CommandHandlers._on_command_long,
    "COMMAND_INT": CommandHandlers._on_command_int,
    "SET_POSITION_TARGET_LOCAL_NED": OffboardControl._on_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": OffboardControl._on_position_target_global_int,
    "SET_ATTITUDE_TARGET": OffboardControl._on_attitude_target,
    "PARAM_REQUEST_LIST": CommandHandlers._on_param_list,
    "PARAM_REQUEST_READ": CommandHandlers._on_param_read,
    "PARAM_SET": CommandHandlers._on_param_set,
    "TIMESYNC": CommandHandlers._on_timesync,
    "FILE_TRANSFER_PROTOCOL": ServiceHandlers._on_ftp,
    "LOG_REQUEST_LIST": ServiceHandlers._on_log_request_list,
    "LOG_REQUEST_DATA": ServiceHandlers._on_log_quiet,
    "LOG_REQUEST_END": ServiceHandlers._on_log_quiet,
    "LOG_ERASE": ServiceHandlers._on_log_quiet,
}

_COMMANDS = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: CommandHandlers._cmd_arm,
    M.MAV_CMD_NAV_TAKEOFF: CommandHandlers._cmd_takeoff,
    M.MAV_CMD_NAV_LAND: CommandHandlers._cmd_land,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: CommandHandlers._cmd_rtl,
    M.MAV_CMD_DO_REPOSITION: CommandHandlers._cmd_reposition,
    M.MAV_CMD_DO_SET_MODE: CommandHandlers._cmd_set_mode,
    M.MAV_CMD_REQUEST_MESSAGE: CommandHandlers._cmd_request_message,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: CommandHandlers._cmd_set_interval,
    M.MAV_CMD_GET_MESSAGE_INTERVAL: CommandHandlers._cmd_get_interval,
    M.MAV_CMD_GET_HOME_POSITION: CommandHandlers._cmd_home,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: CommandHandlers._cmd_capabilities,
}
