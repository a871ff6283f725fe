"""The SITL autopilot's telemetry builder: which messages it streams, at which rates, with what in them.

``TelemetryBuilder`` keeps one interval and one due time per stream, returns
the messages due at each tick (``_telemetry``, called by ``Autopilot.tick``) and
builds any of them on request (``_build``, for REQUEST_MESSAGE and the other
requests the command handlers answer). It reports the state of the mode machine
(``sitl_sim.autopilot.modes``) and of the vehicle's last snapshot.

Notes
-----
PX4 behaviour implemented here:

- HEARTBEAT from compid 1, ``MAV_AUTOPILOT_PX4``, ``MAV_TYPE_QUADROTOR``,
  PX4 custom modes (``CUSTOM_MODE_ENABLED`` always set, honest armed bit),
  ``MAV_STATE_CRITICAL`` while a failsafe is active.
- Streams at PX4-like rates (``STREAM_DEFAULT_HZ``): HEARTBEAT, SYS_STATUS
  (the pre-arm check bit is honest), EXTENDED_SYS_STATE (landed state),
  LOCAL_POSITION_NED (zero at the fleet origin), ATTITUDE_QUATERNION, ATTITUDE,
  GLOBAL_POSITION_INT, HOME_POSITION and SYSTEM_TIME (1 Hz: the Unix clock and
  the time since boot of one instant, ``time_unix_usec`` computed from the very
  milliseconds of ``time_boot_ms``); SET_MESSAGE_INTERVAL changes a rate
  (``-1`` stops a stream, ``0`` restores its default). AUTOPILOT_VERSION (as
  PX4 v1.14.0; its capabilities include MISSION_INT, MISSION_FENCE,
  MISSION_RALLY, SET_ATTITUDE_TARGET and the two SET_POSITION_TARGET messages) is
  sent on request only.
- GPS_RAW_INT at 1 Hz (PX4's default): a 3-D fix at the true position (10
  satellites, HDOP 0.8), no fix if the position is not finite. HIGHRES_IMU off
  until SET_MESSAGE_INTERVAL asks for it: the specific force (accelerometer,
  m/s², FRD, from the simulated acceleration), the body rates (rad/s, FRD), the
  Earth's field (``MAG_FIELD_NED_GAUSS`` turned into the body, gauss) and ISA
  pressure, pressure altitude and temperature at the true altitude.
- BATTERY_STATUS at 0.5 Hz, and the battery fields of SYS_STATUS, come from the simulated
  battery of ``sitl_sim.autopilot.failures``, which builds them.
- Each vehicle's streams run at a phase of its own, as vehicles booted at
  different times do.
- Frames: every NED/FRD quantity goes through ``protocol.frames``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from protocol.frames import (
    enu_to_ned,
    flu_to_frd,
    ned_to_enu,
    ned_to_geodetic,
    quat_enu_flu_to_ned_frd,
    quat_to_euler,
    rotmat_to_quat,
    yaw_enu_to_ned,
)
from protocol.mavlink import Px4MainMode, mavlink, system_time_msg
from sitl_sim.autopilot.base import AutopilotBase, AutopilotConfig, FloatArray, VehicleSnapshot
from sitl_sim.autopilot.modes import LAND, TAKEOFF, Failsafe
from sitl_sim.params import ParamSet

__all__ = [
    "MAG_FIELD_NED_GAUSS",
    "ON_REQUEST_ONLY",
    "STREAM_DEFAULT_HZ",
    "TelemetryBuilder",
    "default_interval_s",
]

M = mavlink

STREAM_DEFAULT_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
}
"""Default telemetry rates (Hz) per message id, close to PX4's onboard/normal link profiles.

0 Hz: a stream that is off until SET_MESSAGE_INTERVAL asks for it (HIGHRES_IMU, as on
PX4's normal link).
"""


def default_interval_s(mid: int) -> float:
    """The default interval (s) of stream ``mid``: ``inf`` for a stream off by default."""
    hz = STREAM_DEFAULT_HZ[mid]
    return 1.0 / hz if hz > 0.0 else math.inf

ON_REQUEST_ONLY = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
"""Message ids that are built on request (REQUEST_MESSAGE) but never streamed."""

MAG_FIELD_NED_GAUSS = (0.216, 0.011, 0.427)
"""The Earth's field the simulated magnetometer measures (NED, gauss): about that of the
default origin (Zurich, 47.4° N 8.5° E; 63° inclination), one field for the whole world."""

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_GRAVITY_M_S2 = 9.81
_IMU_FIELDS = 0x1FFF  # acc, gyro, mag, absolute and differential pressure, pressure altitude, temperature
_GPS_SATELLITES = 10
_GPS_HDOP, _GPS_VDOP = 0.8, 1.2
_GPS_H_ACC_M, _GPS_V_ACC_M, _GPS_VEL_ACC_M_S = 0.3, 0.5, 0.2

_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_GEOFENCE | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK
)

_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
)
_FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # reported as PX4 v1.14.0 release


class TelemetryBuilder(AutopilotBase):
    """The autopilot's streams and the messages in them (see the module docstring).

    Reports the state of the mode machine mixed in beside it in
    ``sitl_sim.autopilot.Autopilot``: the attributes annotated here.
    """

    mode: tuple[int, int]
    armed: bool
    _failsafe: Failsafe | None
    _on_ground: bool

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self._interval: dict[int, float] = {k: default_interval_s(k) for k in STREAM_DEFAULT_HZ}
        # Each vehicle's streams start at a phase of their own (golden-ratio spread by sysid), as
        # vehicles booted at different times do: in step, a fleet's telemetry arrives in bursts of
        # every vehicle at once in one tick and none in the next.
        self._phase = (config.sysid * _GOLDEN) % 1.0
        self._due: dict[int, float] = {k: self._phase * min(iv, 1.0) for k, iv in self._interval.items()}
        self._att_cache: tuple[float, FloatArray, FloatArray] | None = None

    def _set_interval(self, mid: int, interval_s: float) -> None:
        """Stream ``mid`` every ``interval_s`` (``inf``: stopped) from now on."""
        self._interval[mid] = interval_s
        # The vehicle's phase, but the first message within a second (a slow or stopped stream).
        self._due[mid] = self._now + self._phase * min(interval_s, 1.0)

    def _telemetry(self, now: float, s: VehicleSnapshot) -> list[Any]:
        out = []
        for mid, interval in self._interval.items():
            if not math.isfinite(interval) or now < self._due[mid]:
                continue
            nxt = self._due[mid] + interval
            self._due[mid] = nxt if nxt > now else now + interval
            out.append(self._build(mid, now, s))
        return out

    def _build(self, mid: int, now: float, s: VehicleSnapshot | None) -> Any:
        tb = int(now * 1000) & 0xFFFFFFFF
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            uid = 0x5241_4453_0000_0000 | self.cfg.sysid
            return M.MAVLink_autopilot_version_message(
                _CAPABILITIES, _FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid,
                [0] * 18)
        if mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            h_ned = enu_to_ned(self._home)
            lat, lon, alt = self._home_lla
            return M.MAVLink_home_position_message(
                round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                float(h_ned[0]), float(h_ned[1]), float(h_ned[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                int(now * 1e6))
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS if self._prearm_ok() else _SENSORS & ~M.MAV_SYS_STATUS_PREARM_CHECK
            return M.MAVLink_sys_status_message(_SENSORS, _SENSORS, health, 100, 16200, -1, 100,
                                                0, 0, 0, 0, 0, 0, 0, 0, 0)
        if mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return system_time_msg(int(now * 1000), self._unix_offset_us)
        if mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self._landed_state())
        if s is None:
            s = self._state if self._state is not None else VehicleSnapshot(
                self._home, np.zeros(3), np.eye(3), np.zeros(3), True)
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = enu_to_ned(s.pos_enu), enu_to_ned(s.vel_enu)
            return M.MAVLink_local_position_ned_message(tb, *map(float, p), *map(float, v))
        q_ned, w_frd = self._attitude_ned(now, s)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return M.MAVLink_attitude_quaternion_message(tb, *map(float, q_ned), *map(float, w_frd),
                                                         [0.0, 0.0, 0.0, 0.0])
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            rpy = quat_to_euler(q_ned)
            return M.MAVLink_attitude_message(tb, *map(float, rpy), *map(float, w_frd))
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            p_ned = enu_to_ned(s.pos_enu)
            v_ned = enu_to_ned(s.vel_enu)
            o = self.cfg.origin
            lat, lon, alt = ned_to_geodetic(p_ned, o.lat_deg, o.lon_deg, o.alt_m)
            hdg = math.degrees(float(yaw_enu_to_ned(self._yaw_now()))) % 360.0
            return M.MAVLink_global_position_int_message(
                tb, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000),
                round((float(alt) - self._home_lla[2]) * 1000),
                *(int(np.clip(round(c * 100), -32768, 32767)) for c in v_ned), int(hdg * 100) % 36000)
        if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            return self._gps_raw_int(now, s)
        if mid == M.MAVLINK_MSG_ID_HIGHRES_IMU:
            return self._highres_imu(now, s, w_frd)
        raise KeyError(mid)

    def _gps_raw_int(self, now: float, s: VehicleSnapshot) -> Any:
        """GPS_RAW_INT of a receiver at the true position: a 3-D fix while the position is finite."""
        p_ned, v_ned = enu_to_ned(s.pos_enu), enu_to_ned(s.vel_enu)
        us = int(now * 1e6)
        if not (np.all(np.isfinite(p_ned)) and np.all(np.isfinite(v_ned))):
            return M.MAVLink_gps_raw_int_message(us, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 0xFFFF, 0xFFFF, 0xFFFF,
                                                 0xFFFF, 0, 0, 0, 0, 0, 0, 0)
        o = self.cfg.origin
        lat, lon, alt = ned_to_geodetic(p_ned, o.lat_deg, o.lon_deg, o.alt_m)
        ground = math.hypot(float(v_ned[0]), float(v_ned[1]))
        cog = round(math.degrees(math.atan2(float(v_ned[1]), float(v_ned[0]))) % 360.0 * 100) % 36000
        alt_mm = round(float(alt) * 1000)
        # The world has no geoid: the ellipsoid height is the MSL altitude.
        return M.MAVLink_gps_raw_int_message(
            us, M.GPS_FIX_TYPE_3D_FIX, round(float(lat) * 1e7), round(float(lon) * 1e7), alt_mm,
            round(_GPS_HDOP * 100), round(_GPS_VDOP * 100), min(round(ground * 100), 0xFFFE), cog,
            _GPS_SATELLITES, alt_mm, round(_GPS_H_ACC_M * 1000), round(_GPS_V_ACC_M * 1000),
            round(_GPS_VEL_ACC_M_S * 1000), 0, 0)

    def _highres_imu(self, now: float, s: VehicleSnapshot, w_frd: FloatArray) -> Any:
        """HIGHRES_IMU of ideal sensors: specific force and rates in FRD, the field, ISA pressure."""
        R = np.asarray(s.R_enu_flu, dtype=float)
        acc = np.zeros(3) if s.acc_enu is None else np.asarray(s.acc_enu, dtype=float)
        # An accelerometer measures the specific force a − g: +g up at rest.
        f_frd = flu_to_frd(R.T @ (acc + np.array([0.0, 0.0, _GRAVITY_M_S2])))
        mag_frd = flu_to_frd(R.T @ ned_to_enu(MAG_FIELD_NED_GAUSS))
        alt_amsl = float(s.pos_enu[2]) + self.cfg.origin.alt_m
        # ISA troposphere: pressure (hPa) and temperature (°C) at the altitude above mean sea level.
        p_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt_amsl) ** 5.25588
        temp_c = 15.0 - 0.0065 * alt_amsl
        return M.MAVLink_highres_imu_message(int(now * 1e6), *map(float, f_frd), *map(float, w_frd),
                                             *map(float, mag_frd), p_hpa, 0.0, alt_amsl, temp_c,
                                             _IMU_FIELDS, 0)

    def _attitude_ned(self, now: float, s: VehicleSnapshot) -> tuple[FloatArray, FloatArray]:
        """Attitude quaternion (FRD -> NED) and body rates (FRD), computed once per tick."""
        if self._att_cache is None or self._att_cache[0] != now:
            q = quat_enu_flu_to_ned_frd(rotmat_to_quat(s.R_enu_flu))
            self._att_cache = (now, q, flu_to_frd(s.omega_flu))
        return self._att_cache[1], self._att_cache[2]

    def _heartbeat(self) -> Any:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode[0] in (Px4MainMode.AUTO, Px4MainMode.OFFBOARD):
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode[0] == Px4MainMode.AUTO:
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if self._failsafe is not None:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        custom = (self.mode[0] << 16) | (self.mode[1] << 24)
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, custom, status, 3)

    def _landed_state(self) -> int:
        if self._on_ground and not (self.armed and self.mode == TAKEOFF):
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode == TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode == LAND:
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _prearm_ok(self) -> bool:
        return self._inside_fence(self._pos_now()) and self.mode != LAND
