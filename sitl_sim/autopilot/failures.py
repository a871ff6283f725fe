"""Failure injection as PX4 SITL has it, and PX4's reactions: failure detector, battery, position, links.

``FailureInjection`` is mixed in first in ``sitl_sim.autopilot.Autopilot``. It takes
MAV_CMD_INJECT_FAILURE (COMMAND_LONG or COMMAND_INT), holds the state of every unit
it broke, and each tick (``_failure_tick``) runs what PX4's commander, failure
detector, battery simulator and estimator do about it. What the failures do to the
physics leaves through ``TickOutput`` (``rotor_effectiveness``, and ``armed`` False
while a flight termination holds the motors off); what they do to the links through
``link_loss``, which the node applies (``sitl_sim.node``).

Notes
-----
MAVLink contract implemented here (PX4 v1.14: ``mavlink_receiver`` for the gate, the
failure injector of the failure detector for motors, ``SimulatorMavlink`` for GPS and
``BatterySimulator`` for the battery; the commander's failsafe state machine for the
reactions):

- MAV_CMD_INJECT_FAILURE: param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3 instance (0:
  all; NaN: 0), each rounded to the nearest integer. DENIED while ``SYS_FAILURE_EN`` is 0,
  as PX4 (MAVSDK's failure plugin reads that parameter and reports DISABLED itself).
  Taken: FAILURE_UNIT_SYSTEM_MOTOR OFF / SLOW / OK (instance 1..4 in PX4's quadrotor X
  numbering, 1 front right, 2 back left, 3 front left, 4 back right), FAILURE_UNIT_SENSOR_GPS
  OFF / OK (instance 1), FAILURE_UNIT_SYSTEM_BATTERY OFF / OK (instance 1),
  FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL OFF / INTERMITTENT / OK (instance 1 the offboard link,
  2 the GCS link). Any other unit or type: UNSUPPORTED, as PX4 answers what no simulator
  implements; an instance the vehicle does not have: DENIED.
- Motor OFF stops the rotor (its thrust decays with the motor lag), SLOW leaves it
  ``SIM_FAIL_MOT_EFF`` of the thrust it is commanded; the mixer is not told (PX4's
  ``CA_FAILURE_MODE`` 0), so a quadrotor with a stopped motor cannot hold its attitude
  and falls, tumbling. The failure detector: a stopped motor's ESC stops reporting, and
  300 ms later (``FD_ACT_EN``) "Motor failure detected" and ``COM_ACT_FAIL_ACT`` (0
  warning, 1 Hold, 2 Land, 3 Return, 4 terminate); roll beyond ``FD_FAIL_R`` or pitch
  beyond ``FD_FAIL_P`` (degrees) for ``FD_FAIL_R_TTRI`` / ``FD_FAIL_P_TTRI`` s is a
  critical failure: within ``COM_LKDOWN_TKO`` + ``COM_SPOOLUP_TIME`` s of arming a
  lockdown (disarm: "Critical failure detected: lockdown"), later a flight termination
  ("Critical failure detected: terminate flight") unless the circuit breaker
  ``CBRK_FLIGHTTERM`` is 121212, PX4's default. Terminated: motors off, PX4 main mode
  MANUAL, HEARTBEAT ``MAV_STATE_FLIGHT_TERMINATION``, every mode change, take-off and
  arming DENIED, for good (as PX4, until reboot).
- GPS OFF: GPS_RAW_INT reports no fix at once; the estimator dead-reckons for
  ``EKF2_NOAID_TOUT`` (µs), then its horizontal position is invalid: LOCAL_POSITION_NED
  and GLOBAL_POSITION_INT stop, as PX4 sends them only while valid, and a vehicle flying
  a mode that needs a position falls back (PX4's mode fallback: Hold, Return and Land
  cannot run) to Descend ("Failsafe activated: no local position, switching to
  Descend"): reported as AUTO.LAND, level, at ``MPC_LAND_SPEED``, braking its horizontal
  velocity (the SITL has no wind to drift in), auto-disarmed after touch-down. Modes that
  need a position and take-off are DENIED meanwhile. GPS OK: a fix and a valid position
  at once; a vehicle still descending returns to OFFBOARD if setpoints stream, else Hold.
- Battery: as PX4's SITL battery, the charge drains linearly over ``SIM_BAT_DRAIN`` s
  while armed down to ``SIM_BAT_MIN_PCT`` % and is full again once disarmed; OFF
  empties it (``BatterySimulator``'s forced empty battery). Below ``BAT_LOW_THR``,
  ``BAT_CRIT_THR``, ``BAT_EMERGEN_THR`` (shares, not %) the warning rises (never falls
  while armed) and PX4's reactions follow, each once per level: low "Low battery level,
  return advised"; critical and emergency by ``COM_LOW_BAT_ACT`` (0 warning: "Critical
  battery level, land now" / "Emergency battery level, land immediately"; 1 Return; 2
  Land; 3 Return at critical, Land at emergency). SYS_STATUS carries the voltage (4
  cells, 3.6 to 4.05 V) and remaining %, BATTERY_STATUS (0.5 Hz) the same and the
  charge state.
- MAVLink signal OFF: the link neither sends nor receives; INTERMITTENT: each datagram
  is lost, each way, with probability ``SIM_FAIL_LNK_PCT`` % (a seeded draw of the
  node's). An INJECT_FAILURE of this unit, and its answer, always get through, as PX4's
  console would (the ``failure`` shell command), so a vehicle cut off on every link can
  be mended.
  With its ground station silent for ``COM_DL_LOSS_T`` s (no MAV_TYPE_GCS HEARTBEAT)
  the vehicle says "Connection to ground station lost" and runs ``NAV_DLL_ACT`` (0
  none, PX4's default; 1 Hold, 2 Return, 3 Land, 5 terminate, 6 lockdown), never in
  Land; "Data link regained" when it hears one again. In OFFBOARD the setpoints stop
  with the link, so the offboard-loss failsafe (``COM_OF_LOSS_T``, ``COM_OBL_ACT``)
  acts first.
- A Return or Land failsafe enters Hold for ``COM_FAIL_ACT_T`` s first ("Failsafe
  activated: entering Hold for N seconds"), as PX4's, unless one beyond Hold is under way
  already; while a failsafe acts (its hold included) HEARTBEAT says ``MAV_STATE_CRITICAL``.
  Without a position, Hold, Return and Land become Descend. A mode the operator commands,
  or the disarm, ends it.
- SYS_STATUS health: GPS unhealthy while the GPS is off, motor outputs while a motor
  failure is detected or the flight terminated, battery at critical and below; the
  pre-arm bit with any of them.

Beyond PX4 v1.14's SITL, which answers them UNSUPPORTED or lets them do nothing: a SLOW
motor (a degraded rotor, through the rotor effectiveness) and the MAVLink signal (the
links themselves), so that what a ground station does about a weak vehicle or a lost link
can be flown; and the motor OFF stops the rotor in the physics, as Gazebo's motor-failure
plugin does, where PX4's own injector only silences the ESC report (PX4's removal of a
failed motor from the allocation, ``CA_FAILURE_MODE`` 1, is not modelled). Not modelled
either, so UNSUPPORTED: GPS STUCK and WRONG, and the other sensors (PX4 v1.14's SITL breaks
the IMU, magnetometer and barometer too; nothing here reads them).

Units: SI inside, PX4's units in parameters (degrees, µs, shares). Frames: roll and
pitch for the failure detector are PX4's (FRD body in NED), from ``protocol.frames``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.frames import quat_enu_flu_to_ned_frd, quat_to_euler, rotmat_to_quat
from protocol.mavlink import Px4MainMode, mavlink
from sitl_sim.autopilot.auto_mission import MISSION
from sitl_sim.autopilot.base import (
    AutopilotBase,
    AutopilotConfig,
    LogLine,
    SimSetpoint,
    VehicleSnapshot,
)
from sitl_sim.autopilot.modes import HOLD, LAND, OFFBOARD, RTL, TAKEOFF, Offboard
from sitl_sim.params import PARAM_TYPE_INT32, PARAM_TYPE_REAL32, ParamSet, ParamSpec

__all__ = [
    "FAILURE_PARAM_SPECS",
    "LINK_COUNT",
    "PX4_MOTOR_ROTOR",
    "TERMINATED",
    "FailureInjection",
    "passes_link_failure",
]

M = mavlink

PX4_MOTOR_ROTOR = (3, 1, 0, 2)
"""The airframe's rotor (``sitl_sim.airframe``: front-left first, counter-clockwise) of PX4's
quadrotor X motors 1..4 (front right, back left, front left, back right)."""

LINK_COUNT = 2
"""Links of a vehicle, by link id: 0 the offboard link, 1 the GCS link (``sitl_sim.node``)."""

TERMINATED = (Px4MainMode.MANUAL, 0)
"""PX4's custom mode of its flight-termination state (no custom mode of its own)."""

_i, _f = PARAM_TYPE_INT32, PARAM_TYPE_REAL32
FAILURE_PARAM_SPECS = (
    ParamSpec("SYS_FAILURE_EN", _i, 0, 0, 1, "failure injection (MAV_CMD_INJECT_FAILURE) enabled (1)"),
    ParamSpec("FD_FAIL_R", _i, 60, 60, 180, "deg: roll beyond this is a critical failure"),
    ParamSpec("FD_FAIL_P", _i, 60, 60, 180, "deg: pitch beyond this is a critical failure"),
    ParamSpec("FD_FAIL_R_TTRI", _f, 0.3, 0.02, 5.0, "s the roll must stay beyond FD_FAIL_R"),
    ParamSpec("FD_FAIL_P_TTRI", _f, 0.3, 0.02, 5.0, "s the pitch must stay beyond FD_FAIL_P"),
    ParamSpec("FD_ACT_EN", _i, 1, 0, 1, "motor failure detection from ESC telemetry enabled (1)"),
    ParamSpec("COM_ACT_FAIL_ACT", _i, 0, 0, 4,
              "motor failure action: 0 warning, 1 Hold, 2 Land, 3 Return, 4 terminate"),
    ParamSpec("CBRK_FLIGHTTERM", _i, 121212, 0, 121212,
              "121212: circuit breaker, a critical failure terminates no flight; else it does"),
    ParamSpec("COM_LKDOWN_TKO", _f, 3.0, -1.0, 5.0,
              "s after COM_SPOOLUP_TIME within which a critical failure is a lockdown (disarm)"),
    ParamSpec("COM_SPOOLUP_TIME", _f, 1.0, 0.0, 5.0, "s the motors spool up after arming"),
    ParamSpec("EKF2_NOAID_TOUT", _i, 5_000_000, 500_000, 10_000_000,
              "us the estimator dead-reckons without GPS before its position is invalid"),
    ParamSpec("NAV_DLL_ACT", _i, 0, 0, 6,
              "ground station link loss action: 0 none, 1 Hold, 2 Return, 3 Land, 5 terminate, 6 lockdown"),
    ParamSpec("COM_DL_LOSS_T", _i, 10, 5, 300, "s without a ground station heartbeat: link lost"),
    ParamSpec("BAT_LOW_THR", _f, 0.15, 0.12, 0.5, "battery share below which the warning is low"),
    ParamSpec("BAT_CRIT_THR", _f, 0.07, 0.05, 0.25, "battery share below which the warning is critical"),
    ParamSpec("BAT_EMERGEN_THR", _f, 0.05, 0.03, 0.1, "battery share below which the warning is emergency"),
    ParamSpec("COM_LOW_BAT_ACT", _i, 0, 0, 3,
              "battery action: 0 warning, 1 Return, 2 Land, 3 Return at critical, Land at emergency"),
    ParamSpec("SIM_BAT_DRAIN", _f, 60.0, 1.0, 86400.0, "s the simulated battery takes to drain while armed"),
    ParamSpec("SIM_BAT_MIN_PCT", _f, 50.0, 0.0, 100.0, "% the simulated battery drains down to"),
    ParamSpec("SIM_FAIL_MOT_EFF", _f, 0.5, 0.0, 1.0,
              "share of its commanded thrust a motor makes after FAILURE_TYPE_SLOW"),
    ParamSpec("SIM_FAIL_LNK_PCT", _f, 50.0, 0.0, 100.0,
              "% of datagrams lost each way on a link with FAILURE_TYPE_INTERMITTENT"),
)
"""The parameters of failure injection and of the reactions to it (PX4's names; SIM_FAIL_* the SITL's)."""

_CBRK_FLIGHTTERM_KEY = 121212
_ESC_TIMEOUT_S = 0.3  # PX4's failure detector: an ESC silent this long has failed
_N_MOTORS = 4
_N_CELLS = 4
_CELL_EMPTY_V, _CELL_FULL_V = 3.6, 4.05
_UINT16_MAX = 0xFFFF
_INT16_MAX = 0x7FFF

_OK, _OFF, _SLOW, _INTERMITTENT = (M.FAILURE_TYPE_OK, M.FAILURE_TYPE_OFF, M.FAILURE_TYPE_SLOW,
                                   M.FAILURE_TYPE_INTERMITTENT)
_UNITS = {
    M.FAILURE_UNIT_SYSTEM_MOTOR: ("motor", (_OK, _OFF, _SLOW), _N_MOTORS),
    M.FAILURE_UNIT_SENSOR_GPS: ("GPS", (_OK, _OFF), 1),
    M.FAILURE_UNIT_SYSTEM_BATTERY: ("battery", (_OK, _OFF), 1),
    M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL: ("MAVLink signal", (_OK, _OFF, _INTERMITTENT), LINK_COUNT),
}
_TYPE_NAMES = {_OK: "ok", _OFF: "off", _SLOW: "slow", _INTERMITTENT: "intermittent"}

_BAT_NONE, _BAT_LOW, _BAT_CRITICAL, _BAT_EMERGENCY = 0, 1, 2, 3
_CHARGE_STATE = (M.MAV_BATTERY_CHARGE_STATE_OK, M.MAV_BATTERY_CHARGE_STATE_LOW,
                 M.MAV_BATTERY_CHARGE_STATE_CRITICAL, M.MAV_BATTERY_CHARGE_STATE_EMERGENCY)

# PX4's modes that need a horizontal position; Land needs one too (without, it is Descend).
_NEEDS_POSITION = (HOLD, TAKEOFF, RTL, OFFBOARD, MISSION)
_MODE_COMMANDS = frozenset({M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND,
                            M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_MISSION_START})
_POSITION_COMMANDS = frozenset({M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                                M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_MISSION_START})
_ACTION_NAMES = {"hold": "Hold", "rtl": "Return", "land": "Land", "descend": "Descend"}
_NAV_DLL_ACT = {1: "hold", 2: "rtl", 3: "land", 5: "terminate", 6: "lockdown"}
_COM_ACT_FAIL_ACT = {1: "hold", 2: "land", 3: "rtl", 4: "terminate"}


def passes_link_failure(msg: Any) -> bool:
    """Whether ``msg`` gets through a failed link: an INJECT_FAILURE of the MAVLink signal (the console's)."""
    if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT") or msg.command != M.MAV_CMD_INJECT_FAILURE:
        return False
    return _whole(float(msg.param1)) == M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL


def _whole(x: float) -> int | None:
    """A command parameter as PX4 reads an integer one (rounded); None if it is not a finite one >= 0."""
    if not math.isfinite(x) or x < 0 or x > 1e6:
        return None
    return int(x + 0.5)


@dataclass
class _Failsafe:
    """A failsafe action under way: its cause, action, the mode it put the vehicle in and a pending action."""

    cause: str
    action: str
    mode: tuple[int, int]
    pending_at: float | None = None


class FailureInjection(AutopilotBase):
    """Injected failures and PX4's reactions to them (see the module docstring).

    Reads the mode machine's state annotated here and drives its transitions
    (``_set_mode``, ``_enter_hold``, ``_enter_land``, ``_enter_rtl``, ``_arm``); answers
    with the command handlers' ``_ack``; adjusts the telemetry builder's messages
    (``_build``, ``_telemetry``).
    """

    mode: tuple[int, int]
    armed: bool
    _on_ground: bool
    _armed_since: float | None
    _offboard: Offboard
    _hold_yaw: float

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self._rotor_eff = [1.0] * _N_MOTORS
        self._esc_off_since: list[float | None] = [None] * _N_MOTORS
        self._motor_failure = False
        self._gps_off_since: float | None = None
        self._position_valid = True
        self._descending = False
        self._battery_empty = False
        self._battery_share = 1.0
        self._battery_warning = _BAT_NONE
        self._link_state = [_OK] * LINK_COUNT
        self._terminated = False
        self._tilted_since: list[float | None] = [None, None]
        self._critical_reported = False
        self._failsafe_run: _Failsafe | None = None
        self._gcs_heard: float | None = None
        self._gcs_lost = False
        self._fail_last: float | None = None

    # ------------------------------------------------------------------ what the node reads

    @property
    def rotor_effectiveness(self) -> tuple[float, float, float, float]:
        """The share of its commanded thrust each rotor makes, in the airframe's rotor order."""
        e = self._rotor_eff
        return e[0], e[1], e[2], e[3]

    @property
    def link_loss(self) -> tuple[float, ...]:
        """The probability that a datagram is lost, each way, on each link (by link id: ``LINK_COUNT``)."""
        share = self._p("SIM_FAIL_LNK_PCT") / 100.0
        return tuple(1.0 if s == _OFF else share if s == _INTERMITTENT else 0.0 for s in self._link_state)

    @property
    def terminated(self) -> bool:
        """True once a flight termination holds the motors off (for good)."""
        return self._terminated

    @property
    def motors_on(self) -> bool:
        """Whether the motors run: armed and not terminated."""
        return self.armed and not self._terminated

    # ------------------------------------------------------------------ inbound

    def handle(self, msg: Any, now_s: float, link: Any = None) -> list[Any]:
        """As the parts behind it, plus MAV_CMD_INJECT_FAILURE, what failures refuse and the GCS heartbeat."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT" and msg.type == M.MAV_TYPE_GCS and msg.get_srcSystem() != self.sysid:
            self._gcs_heard = now_s
        elif mtype in ("COMMAND_LONG", "COMMAND_INT") and self._for_me(msg):  # type: ignore[attr-defined]
            self._now = now_s
            if msg.command == M.MAV_CMD_INJECT_FAILURE:
                self.counters.commands += 1
                return [self._inject_failure(msg, [float(msg.param1), float(msg.param2), float(msg.param3)])]
            why = self._failure_refusal(int(msg.command), float(msg.param1), float(msg.param2),
                                        float(msg.param3))
            if why is not None:
                self.counters.commands += 1
                return [self._ack(msg, int(msg.command), M.MAV_RESULT_DENIED, why)]  # type: ignore[attr-defined]
        return super().handle(msg, now_s, link)  # type: ignore[call-arg]

    def _failure_refusal(self, cmd: int, p1: float, p2: float, p3: float) -> str | None:
        """Why a failure refuses command ``cmd`` now (None: it does not)."""
        if self._terminated:
            arming = cmd == M.MAV_CMD_COMPONENT_ARM_DISARM and p1 == 1.0
            if cmd in _MODE_COMMANDS or arming:
                return "Denied: flight termination active"
            return None
        if self._position_valid:
            return None
        if cmd in _POSITION_COMMANDS:
            return "Denied: no valid position estimate"
        if cmd == M.MAV_CMD_DO_SET_MODE and all(math.isfinite(x) for x in (p1, p2, p3)):
            mode = (int(p2), int(p3) if int(p2) == Px4MainMode.AUTO else 0)
            if mode in _NEEDS_POSITION:
                return "Denied: no valid position estimate"
        return None

    def _inject_failure(self, msg: Any, p: list[float]) -> Any:
        cmd = M.MAV_CMD_INJECT_FAILURE
        if self.params.get_int("SYS_FAILURE_EN") != 1:
            return self._ack(msg, cmd, M.MAV_RESULT_DENIED,  # type: ignore[attr-defined]
                             "Failure injection disabled (SYS_FAILURE_EN 0)")
        unit, ftype = _whole(p[0]), _whole(p[1])
        instance = 0 if math.isnan(p[2]) else _whole(p[2])
        spec = _UNITS.get(unit) if unit is not None else None
        if spec is None or ftype not in spec[1]:
            self.counters.commands_unsupported += 1
            return self._ack(msg, cmd, M.MAV_RESULT_UNSUPPORTED)  # type: ignore[attr-defined]
        name, _, count = spec
        if instance is None or instance > count:
            return self._ack(msg, cmd, M.MAV_RESULT_DENIED,  # type: ignore[attr-defined]
                             f"Failure injection: no {name} {p[2]:g} (instance 0..{count})")
        assert ftype is not None
        which = range(count) if instance == 0 else (instance - 1,)
        if unit == M.FAILURE_UNIT_SYSTEM_MOTOR:
            eff = {_OK: 1.0, _OFF: 0.0, _SLOW: self._p("SIM_FAIL_MOT_EFF")}[ftype]
            for k in which:
                self._rotor_eff[PX4_MOTOR_ROTOR[k]] = eff
        elif unit == M.FAILURE_UNIT_SENSOR_GPS:
            if ftype == _OFF and self._gps_off_since is None:
                self._gps_off_since = self._now
            elif ftype == _OK:
                self._gps_off_since = None
        elif unit == M.FAILURE_UNIT_SYSTEM_BATTERY:
            self._battery_empty = ftype == _OFF
        else:
            for k in which:
                self._link_state[k] = ftype
        what = "all" if instance == 0 else str(instance)
        self._failure_console(f"CMD_INJECT_FAILURE, {name} {what} {_TYPE_NAMES[ftype]}")
        return self._ack(msg, cmd, M.MAV_RESULT_ACCEPTED)  # type: ignore[attr-defined]

    def _failure_console(self, text: str) -> None:
        """A line for the node's log only, as PX4 prints on its console (no STATUSTEXT)."""
        self._log.append(LogLine(self._now, M.MAV_SEVERITY_WARNING, text))

    # ------------------------------------------------------------------ each tick

    def _failure_tick(self, now: float, s: VehicleSnapshot) -> None:
        """The failure detector, the estimator, the battery and the failsafes, once per tick."""
        dt = 0.0 if self._fail_last is None else max(0.0, now - self._fail_last)
        self._fail_last = now
        if self._failsafe_run is not None:
            self._failsafe_follow(now)
        self._fd_motors(now)
        self._fd_attitude(now, s)
        self._ekf_position(now)
        self._battery_tick(dt)
        self._data_link_tick(now)

    def _fd_flying(self) -> bool:
        return self.armed and not self._on_ground and not self._terminated

    def _fd_motors(self, now: float) -> None:
        for k, e in enumerate(self._rotor_eff):
            off = e == 0.0 and self.armed
            if not off:
                self._esc_off_since[k] = None
            elif self._esc_off_since[k] is None:
                self._esc_off_since[k] = now
        failed = self._p("FD_ACT_EN") == 1 and any(
            t is not None and now - t >= _ESC_TIMEOUT_S for t in self._esc_off_since)
        if failed and not self._motor_failure:
            self._motor_failure = True
            self.notify("Motor failure detected", M.MAV_SEVERITY_CRITICAL)
            action = _COM_ACT_FAIL_ACT.get(self.params.get_int("COM_ACT_FAIL_ACT"))
            if action is not None and self._fd_flying():
                self._failsafe_start("motor failure", action, now)
        elif not failed and self._motor_failure:
            self._motor_failure = False
            self.notify("Motor recovered", M.MAV_SEVERITY_INFO)

    def _fd_attitude(self, now: float, s: VehicleSnapshot) -> None:
        if not self._fd_flying():
            self._tilted_since = [None, None]
            self._critical_reported = False
            return
        lim_r, lim_p = math.radians(self._p("FD_FAIL_R")), math.radians(self._p("FD_FAIL_P"))
        R = np.asarray(s.R_enu_flu, dtype=float)
        # |roll| and |pitch| stay below the tilt (cos tilt = cos roll cos pitch): most ticks end here.
        if float(R[2, 2]) > math.cos(min(lim_r, lim_p)):
            self._tilted_since = [None, None]
            return
        roll, pitch, _ = quat_to_euler(quat_enu_flu_to_ned_frd(rotmat_to_quat(R)))
        critical = False
        checks = ((roll, lim_r, "FD_FAIL_R_TTRI"), (pitch, lim_p, "FD_FAIL_P_TTRI"))
        for k, (angle, lim, ttri) in enumerate(checks):
            if abs(float(angle)) <= lim:
                self._tilted_since[k] = None
                continue
            since = self._tilted_since[k]
            if since is None:
                self._tilted_since[k] = since = now
            critical = critical or now - since >= self._p(ttri)
        if not critical or self._critical_reported:
            return
        self._critical_reported = True
        armed_for = math.inf if self._armed_since is None else now - self._armed_since
        if armed_for < self._p("COM_LKDOWN_TKO") + self._p("COM_SPOOLUP_TIME"):
            self._flight_lockdown("Critical failure detected: lockdown")
        elif self.params.get_int("CBRK_FLIGHTTERM") != _CBRK_FLIGHTTERM_KEY:
            self._flight_terminate("Critical failure detected: terminate flight")

    def _ekf_position(self, now: float) -> None:
        lost = self._gps_off_since
        valid = lost is None or now - lost < self.params.get_int("EKF2_NOAID_TOUT") / 1e6
        if valid == self._position_valid:
            return
        self._position_valid = valid
        if not valid:
            if self._fd_flying() and (self.mode in _NEEDS_POSITION or self.mode == LAND):
                self._failsafe_run = None
                self._failsafe_descend("no local position")
            return
        if self._descending:
            self._descending = False
            if self._failsafe_run is not None and self._failsafe_run.action == "descend":
                self._failsafe_run = None
            if self._fd_flying():
                ob = self._offboard
                if ob.setpoint is not None and now - ob.t <= self._p("COM_OF_LOSS_T"):
                    self._set_mode(OFFBOARD, "position regained")  # type: ignore[attr-defined]
                else:
                    self._enter_hold("position regained")  # type: ignore[attr-defined]
            self.notify("Position estimate regained", M.MAV_SEVERITY_INFO)

    def _battery_tick(self, dt: float) -> None:
        if not self.armed:
            self._battery_share = 1.0
            self._battery_warning = _BAT_NONE
            return
        floor = self._p("SIM_BAT_MIN_PCT") / 100.0
        self._battery_share = max(self._battery_share - dt / self._p("SIM_BAT_DRAIN"), floor)
        level = self._battery_level()
        if level <= self._battery_warning:
            return
        self._battery_warning = level
        act = self.params.get_int("COM_LOW_BAT_ACT")
        if level == _BAT_LOW:
            self.notify("Low battery level, return advised", M.MAV_SEVERITY_WARNING)
            return
        if level == _BAT_CRITICAL:
            cause, action = "critical battery level", {1: "rtl", 2: "land", 3: "rtl"}.get(act)
            warn = ("Critical battery level, land now", M.MAV_SEVERITY_CRITICAL)
        else:
            cause, action = "emergency battery level", {1: "rtl", 2: "land", 3: "land"}.get(act)
            warn = ("Emergency battery level, land immediately", M.MAV_SEVERITY_EMERGENCY)
        if action is None or not self._fd_flying():
            self.notify(*warn)
        else:
            self._failsafe_start(cause, action, self._now)

    def _battery_remaining(self) -> float:
        """The battery's remaining share, 0..1."""
        return 0.0 if self._battery_empty else self._battery_share

    def _battery_level(self) -> int:
        rem = self._battery_remaining()
        if rem < self._p("BAT_EMERGEN_THR"):
            return _BAT_EMERGENCY
        if rem < self._p("BAT_CRIT_THR"):
            return _BAT_CRITICAL
        return _BAT_LOW if rem < self._p("BAT_LOW_THR") else _BAT_NONE

    def _data_link_tick(self, now: float) -> None:
        heard = self._gcs_heard
        if heard is None:
            return
        lost = now - heard > self._p("COM_DL_LOSS_T")
        if lost == self._gcs_lost:
            return
        self._gcs_lost = lost
        if not lost:
            self.notify("Data link regained", M.MAV_SEVERITY_INFO)
            return
        self.notify("Connection to ground station lost", M.MAV_SEVERITY_WARNING)
        action = _NAV_DLL_ACT.get(self.params.get_int("NAV_DLL_ACT"))
        if action is not None and self._fd_flying() and self.mode != LAND:
            self._failsafe_start("ground station link lost", action, now)

    # ------------------------------------------------------------------ failsafe actions

    def _failsafe_start(self, cause: str, action: str, now: float) -> None:
        """Run ``action`` for ``cause``: after ``COM_FAIL_ACT_T`` s in Hold where PX4 waits so."""
        if action == "terminate":
            self._flight_terminate(f"Failsafe activated: {cause}, flight terminated")
            return
        if action == "lockdown":
            self._flight_lockdown(f"Failsafe activated: {cause}, lockdown")
            return
        if not self._position_valid:
            action = "descend"
        delay = self._p("COM_FAIL_ACT_T")
        # PX4 holds first only when no failsafe beyond Hold is under way already.
        run = self._failsafe_run
        under_way = run is not None and run.pending_at is None and run.action != "hold"
        if action in ("rtl", "land") and delay > 0.1 and not under_way:
            self._enter_hold(f"failsafe: {cause}")  # type: ignore[attr-defined]
            self._failsafe_run = _Failsafe(cause, action, self.mode, now + delay)
            self.notify(f"Failsafe activated: {cause}, entering Hold for {round(delay)} seconds",
                        M.MAV_SEVERITY_CRITICAL)
            return
        self._failsafe_act(cause, action)

    def _failsafe_act(self, cause: str, action: str) -> None:
        if action == "descend":
            self._failsafe_descend(cause)
            return
        reason = f"failsafe: {cause}"
        if action == "hold":
            self._enter_hold(reason)  # type: ignore[attr-defined]
        elif action == "rtl":
            self._enter_rtl(reason)  # type: ignore[attr-defined]
        else:
            self._enter_land(reason)  # type: ignore[attr-defined]
        self._failsafe_run = _Failsafe(cause, action, self.mode)
        self.notify(f"Failsafe activated: {cause}, switching to {_ACTION_NAMES[action]}",
                    M.MAV_SEVERITY_CRITICAL)

    def _failsafe_follow(self, now: float) -> None:
        """Run a pending action when due; forget a failsafe the vehicle left (disarmed, another mode)."""
        fs = self._failsafe_run
        assert fs is not None
        if not self.armed:
            self._failsafe_run = None
            return
        if fs.action == "rtl" and fs.pending_at is None and self.mode == LAND:
            fs.mode = LAND  # Return goes on with Land at home
        if self.mode != fs.mode:
            self._failsafe_run = None
            return
        if fs.pending_at is not None and now >= fs.pending_at:
            self._failsafe_act(fs.cause, fs.action)

    def _failsafe_descend(self, cause: str) -> None:
        self._enter_land(f"failsafe: {cause}")  # type: ignore[attr-defined]
        self._descending = True
        self._failsafe_run = _Failsafe(cause, "descend", self.mode)
        self.notify(f"Failsafe activated: {cause}, switching to Descend", M.MAV_SEVERITY_CRITICAL)

    def _flight_terminate(self, text: str) -> None:
        self._terminated = True
        self._failsafe_run = None
        self._set_mode(TERMINATED, "flight termination")  # type: ignore[attr-defined]
        self.notify(text, M.MAV_SEVERITY_EMERGENCY)

    def _flight_lockdown(self, text: str) -> None:
        self._failsafe_run = None
        self.notify(text, M.MAV_SEVERITY_EMERGENCY)
        self._arm(False, "failure detector")  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ what the vehicle flies and says

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if self.armed and not self._position_valid and self.mode == LAND:
            nan3 = (math.nan, math.nan, math.nan)
            return SimSetpoint(nan3, (0.0, 0.0, -self._p("MPC_LAND_SPEED")), nan3, self._hold_yaw)
        return super()._guidance(s, dt)  # type: ignore[misc]

    def _telemetry(self, now: float, s: VehicleSnapshot) -> list[Any]:
        out: list[Any] = super()._telemetry(now, s)  # type: ignore[misc]
        if self._position_valid:
            return out
        gone = (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
        return [m for m in out if m.get_msgId() not in gone]

    def _build(self, mid: int, now: float, s: VehicleSnapshot | None) -> Any:
        if mid == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            return self._battery_status()
        if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT and self._gps_off_since is not None:
            return M.MAVLink_gps_raw_int_message(int(now * 1e6), M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, _UINT16_MAX,
                                                 _UINT16_MAX, _UINT16_MAX, _UINT16_MAX, 0, 0, 0, 0, 0, 0, 0)
        msg = super()._build(mid, now, s)  # type: ignore[misc]
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            if self._terminated:
                msg.system_status = M.MAV_STATE_FLIGHT_TERMINATION
            elif self._failsafe_run is not None and self.armed:
                msg.system_status = M.MAV_STATE_CRITICAL
        elif mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            unhealthy = 0
            if self._gps_off_since is not None:
                unhealthy |= M.MAV_SYS_STATUS_SENSOR_GPS
            if self._motor_failure or self._terminated:
                unhealthy |= M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            if self._battery_level() >= _BAT_CRITICAL:
                unhealthy |= M.MAV_SYS_STATUS_SENSOR_BATTERY
            if unhealthy:
                unhealthy |= M.MAV_SYS_STATUS_PREARM_CHECK
            msg.onboard_control_sensors_health &= ~unhealthy
            msg.voltage_battery = self._battery_mv()
            msg.battery_remaining = round(self._battery_remaining() * 100)
        return msg

    def _battery_mv(self) -> int:
        cell = _CELL_EMPTY_V + self._battery_remaining() * (_CELL_FULL_V - _CELL_EMPTY_V)
        return round(_N_CELLS * cell * 1000)

    def _battery_status(self) -> Any:
        voltages = [self._battery_mv()] + [_UINT16_MAX] * 9
        return M.MAVLink_battery_status_message(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, _INT16_MAX, voltages, -1, -1, -1,
            round(self._battery_remaining() * 100), 0, _CHARGE_STATE[self._battery_warning])
