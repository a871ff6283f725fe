"""Failure injection as PX4 SITL has it (sitl_sim/autopilot/failures.py) and PX4's reactions to it.

Two parts. The first flies one ``Autopilot`` on a ``LockstepSim`` in the loop, as
``sitl_sim.node`` does, on the simulated clock: MAV_CMD_INJECT_FAILURE's answers (denied
while ``SYS_FAILURE_EN`` is 0, UNSUPPORTED for what no simulator implements, DENIED for an
instance the vehicle lacks), a stopped motor (the vehicle falls and tumbles; the failure
detector: "Motor failure detected", then lockdown or flight termination as PX4 decides), a
weak one, the GPS (no fix, the position lost after the estimator's dead reckoning, Descend),
the battery (low, critical, emergency and ``COM_LOW_BAT_ACT``), the ground-station link and
its failsafe, and FAILURE_TYPE_OK. The second runs a real ``sitl-sim`` and flies the same
failures through MAVSDK's failure plugin (native 4.x binding) and pymavlink on its links.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Iterable
from typing import Any

import numpy as np
import pytest
from sitl_helpers import SitlProcess, connect_autopilot, first, heartbeat_of, recv_until, send_command

from protocol.mavlink import decode_heartbeat, mavlink
from protocol.world import load_scenario
from sitl_sim.autopilot import Autopilot, AutopilotConfig, passes_link_failure
from sitl_sim.fleet import AutopilotFleet
from sitl_sim.lockstep import LockstepSim, SimConfig

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.failure import (  # noqa: E402
    FailureAsync,
    FailureError,
    FailureResult,
    FailureType,
    FailureUnit,
)
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FixType, FlightMode, TelemetryAsync  # noqa: E402

M = mavlink
PAPER = load_scenario("paper")
DT = 0.01
INJECT = M.MAV_CMD_INJECT_FAILURE
MOTOR, GPS = M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_UNIT_SENSOR_GPS
BATTERY, LINK = M.FAILURE_UNIT_SYSTEM_BATTERY, M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL
OK, OFF = M.FAILURE_TYPE_OK, M.FAILURE_TYPE_OFF
SLOW, INTERMITTENT = M.FAILURE_TYPE_SLOW, M.FAILURE_TYPE_INTERMITTENT


def _from_gcs(msg: Any) -> Any:
    msg.get_srcSystem = lambda: 255
    msg.get_srcComponent = lambda: 190
    return msg


def command(cmd: int, *params: float) -> Any:
    p = [float(x) for x in params] + [math.nan] * (7 - len(params))
    return _from_gcs(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))


def param_set(name: str, value: float) -> Any:
    return _from_gcs(M.MAVLink_param_set_message(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32))


class Flight:
    """One vehicle: its ``Autopilot`` ticked at 100 Hz on a ``LockstepSim``, as the node does."""

    def __init__(self, **params: float) -> None:
        self.sim = LockstepSim(SimConfig(n_vehicles=1, scenario=PAPER))
        self.ap = Autopilot(AutopilotConfig.from_scenario(PAPER, 1, self.sim.spawns_enu[0]))
        self.fleet = AutopilotFleet(self.sim, [self.ap])
        self.msgs: list[tuple[float, Any]] = []
        for name, value in {"SYS_FAILURE_EN": 1, **params}.items():
            self.send(param_set(name, value))
            assert self.ap.params[name] == value, name

    @property
    def t(self) -> float:
        return self.sim.t

    def send(self, msg: Any) -> list[Any]:
        return self.ap.handle(msg, self.sim.t)

    def result(self, cmd: int, *params: float) -> int:
        (ack,) = [m for m in self.send(command(cmd, *params)) if m.get_type() == "COMMAND_ACK"]
        return int(ack.result)

    def inject(self, unit: int, ftype: int, instance: float = 0) -> int:
        return self.result(INJECT, unit, ftype, instance)

    def step(self, seconds: float) -> None:
        for _ in range(round(seconds / DT)):
            t = self.sim.t
            (out,) = self.fleet.step(DT)
            self.msgs.extend((t, m) for m in out.messages)

    def until(self, cond: Any, limit_s: float, what: str) -> float:
        """Fly until ``cond()`` holds (within ``limit_s`` simulated s); the time it took."""
        t0 = self.t
        while not cond():
            assert self.t - t0 < limit_s, f"no {what} within {limit_s} s"
            self.step(DT)
        return self.t - t0

    def take_off(self) -> None:
        assert self.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert self.result(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
        self.until(lambda: self.ap.mode_name == "AUTO.LOITER", 10, "hold after take-off")
        self.step(1.0)

    def z(self) -> float:
        return float(self.sim.pos_enu[0][2])

    def tilt_deg(self) -> float:
        return math.degrees(math.acos(min(1.0, max(-1.0, float(self.sim.R_enu_flu[0][2, 2])))))

    def texts(self, since: float = -1.0) -> list[str]:
        """STATUSTEXTs sent since ``since``, the chunks of a long one joined (MAVLink 2 ``id``)."""
        out: list[str] = []
        parts: dict[int, list[str]] = {}
        for t, m in self.msgs:
            if t < since or m.get_type() != "STATUSTEXT":
                continue
            if m.id == 0:
                out.append(m.text)
                continue
            parts.setdefault(m.id, []).append(m.text)
            if len(m.text) < 50:
                out.append("".join(parts.pop(m.id)))
        return out

    def request(self, mid: int) -> Any:
        """The message ``mid`` as the vehicle builds it now (REQUEST_MESSAGE)."""
        (msg,) = [m for m in self.send(command(M.MAV_CMD_REQUEST_MESSAGE, mid)) if m.get_msgId() == mid]
        return msg

    def last(self, mtype: str) -> Any:
        return next(m for _, m in reversed(self.msgs) if m.get_type() == mtype)

    def sent(self, mtype: str, since: float) -> int:
        return sum(1 for t, m in self.msgs if t >= since and m.get_type() == mtype)

    def status(self) -> int:
        """MAV_STATE of a HEARTBEAT asked for now (REQUEST_MESSAGE), not of the last 1 Hz one."""
        return int(decode_heartbeat(self.request(M.MAVLINK_MSG_ID_HEARTBEAT)).system_status)

    def modes(self) -> list[str]:
        return [name for _, name, _ in self.ap.mode_log]


def _changed(flight: Flight) -> bool:
    return flight.ap.rotor_effectiveness != (1.0,) * 4 or any(flight.ap.link_loss)


# --------------------------------------------------------------------------- the command


def test_inject_failure_is_denied_while_sys_failure_en_is_0_as_px4() -> None:
    f = Flight(SYS_FAILURE_EN=0)
    assert f.inject(MOTOR, OFF, 1) == M.MAV_RESULT_DENIED
    assert f.inject(GPS, OFF) == M.MAV_RESULT_DENIED
    f.step(0.05)
    assert "Failure injection disabled (SYS_FAILURE_EN 0)" in f.texts()
    assert not _changed(f) and f.ap.counters.commands_denied == 2


@pytest.mark.parametrize(("unit", "ftype", "instance"), [
    (M.FAILURE_UNIT_SENSOR_GYRO, OFF, 0),       # no simulator of ours breaks it
    (M.FAILURE_UNIT_SYSTEM_SERVO, OFF, 0),
    (M.FAILURE_UNIT_SYSTEM_RC_SIGNAL, OFF, 0),
    (MOTOR, M.FAILURE_TYPE_WRONG, 1),
    (MOTOR, M.FAILURE_TYPE_STUCK, 1),
    (GPS, SLOW, 0),
    (BATTERY, INTERMITTENT, 0),
    (LINK, M.FAILURE_TYPE_GARBAGE, 0),
    (999, OFF, 0),
    (math.nan, OFF, 0),
    (MOTOR, math.inf, 1),
    (-1, OFF, 0),
])
def test_units_and_types_no_simulator_implements_are_unsupported(unit: float, ftype: float,
                                                                  instance: float) -> None:
    f = Flight()
    assert f.inject(unit, ftype, instance) == M.MAV_RESULT_UNSUPPORTED  # type: ignore[arg-type]
    assert not _changed(f)


@pytest.mark.parametrize(("unit", "instance"), [(MOTOR, 5), (MOTOR, -1), (GPS, 2), (BATTERY, 3), (LINK, 3),
                                                (MOTOR, 1e9)])
def test_an_instance_the_vehicle_lacks_is_denied(unit: int, instance: float) -> None:
    f = Flight()
    assert f.inject(unit, OFF, instance) == M.MAV_RESULT_DENIED
    assert not _changed(f)


def test_command_int_and_rounded_parameters_are_taken_as_px4_reads_them() -> None:
    f = Flight()
    msg = _from_gcs(M.MAVLink_command_int_message(1, 1, 0, INJECT, 0, 0, 101.2, 0.8, 2.9, 0.0, 0, 0, 0.0))
    (ack,) = f.send(msg)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert f.ap.rotor_effectiveness == (0.0, 1.0, 1.0, 1.0)  # 2.9 is PX4's motor 3, front left: rotor 0
    assert f.inject(MOTOR, OK, math.nan) == M.MAV_RESULT_ACCEPTED  # NaN instance: all
    assert f.ap.rotor_effectiveness == (1.0,) * 4


def test_px4_motor_numbers_reach_the_airframe_rotors() -> None:
    f = Flight()
    # PX4 quadrotor X: 1 front right, 2 back left, 3 front left, 4 back right; the airframe's rotors
    # run front left, back left, back right, front right (sitl_sim/airframe.py).
    for motor, rotor in ((1, 3), (2, 1), (3, 0), (4, 2)):
        assert f.inject(MOTOR, OFF, motor) == M.MAV_RESULT_ACCEPTED
        eff = [1.0] * 4
        eff[rotor] = 0.0
        assert f.ap.rotor_effectiveness == tuple(eff), motor
        assert f.inject(MOTOR, OK, motor) == M.MAV_RESULT_ACCEPTED
    assert f.inject(MOTOR, OFF, 0) == M.MAV_RESULT_ACCEPTED
    assert f.ap.rotor_effectiveness == (0.0,) * 4


def test_sys_failure_en_out_of_range_is_refused_and_keeps_its_value() -> None:
    f = Flight()
    (echo,) = f.send(param_set("SYS_FAILURE_EN", 2))
    assert echo.get_type() == "PARAM_VALUE" and f.ap.params["SYS_FAILURE_EN"] == 1


# --------------------------------------------------------------------------- motors


def test_a_stopped_motor_drops_the_vehicle_and_the_failure_detector_terminates_the_flight() -> None:
    f = Flight(CBRK_FLIGHTTERM=0)
    f.take_off()
    z0, t0 = f.z(), f.t
    assert f.inject(MOTOR, OFF, 1) == M.MAV_RESULT_ACCEPTED
    detected = f.until(lambda: "Motor failure detected" in f.texts(t0), 1.0, "motor failure detected")
    assert detected == pytest.approx(0.3, abs=0.02)  # PX4: an ESC silent for 300 ms
    f.until(lambda: f.ap.terminated, 3.0, "flight termination")
    assert f.tilt_deg() > 60.0 and f.z() < z0 - 0.5, "it did not tumble and fall"
    assert "Critical failure detected: terminate flight" in f.texts(t0)
    f.step(0.1)
    assert f.status() == M.MAV_STATE_FLIGHT_TERMINATION and f.ap.mode_name == "MANUAL"
    assert not f.sim.armed[0], "the motors still run"
    health = f.request(M.MAVLINK_MSG_ID_SYS_STATUS).onboard_control_sensors_health
    assert not health & M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    f.until(lambda: f.z() == 0.0, 3.0, "the ground")
    # Terminated for good, as PX4: no mode, no take-off, no arming; the motor mended changes nothing.
    assert f.inject(MOTOR, OK, 1) == M.MAV_RESULT_ACCEPTED and f.ap.rotor_effectiveness == (1.0,) * 4
    assert f.result(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3) == M.MAV_RESULT_DENIED
    assert f.result(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_DENIED
    f.until(lambda: not f.ap.armed, 5.0, "auto-disarm on the ground")
    assert f.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_DENIED
    f.step(1.0)
    assert f.status() == M.MAV_STATE_FLIGHT_TERMINATION


def test_with_px4s_circuit_breaker_the_vehicle_falls_armed_and_only_the_motor_failure_is_reported() -> None:
    f = Flight()  # CBRK_FLIGHTTERM 121212, PX4's default: no termination
    f.take_off()
    t0 = f.t
    assert f.inject(MOTOR, OFF, 2) == M.MAV_RESULT_ACCEPTED
    f.until(lambda: f.z() == 0.0, 3.0, "the ground")
    assert f.ap.armed and not f.ap.terminated and f.ap.mode_name == "AUTO.LOITER"
    assert f.texts(t0) == ["Motor failure detected"]
    f.step(0.1)
    assert f.status() == M.MAV_STATE_ACTIVE


def test_a_critical_failure_right_after_arming_is_a_lockdown() -> None:
    f = Flight(CBRK_FLIGHTTERM=0, COM_LKDOWN_TKO=5.0)
    assert f.result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert f.result(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    f.until(lambda: f.z() > 1.0, 5.0, "climb")
    assert f.inject(MOTOR, OFF, 3) == M.MAV_RESULT_ACCEPTED
    f.until(lambda: not f.ap.armed, 3.0, "lockdown")
    assert f.t < f.ap.params["COM_LKDOWN_TKO"] + f.ap.params["COM_SPOOLUP_TIME"]
    assert "Critical failure detected: lockdown" in f.texts() and not f.ap.terminated
    f.step(0.1)
    assert f.status() == M.MAV_STATE_STANDBY


def test_motor_failure_action_terminate_acts_on_the_esc_report_alone() -> None:
    f = Flight(COM_ACT_FAIL_ACT=4)
    f.take_off()
    t0 = f.t
    assert f.inject(MOTOR, OFF, 4) == M.MAV_RESULT_ACCEPTED
    took = f.until(lambda: f.ap.terminated, 1.0, "termination")
    assert took == pytest.approx(0.3, abs=0.02)
    assert "Failsafe activated: motor failure, flight terminated" in f.texts(t0)


def test_a_weak_motor_is_flown_around_and_ok_restores_it() -> None:
    f = Flight(SIM_FAIL_MOT_EFF=0.8)
    f.take_off()
    hold = np.array(f.sim.pos_enu[0])
    t0 = f.t
    assert f.inject(MOTOR, SLOW, 1) == M.MAV_RESULT_ACCEPTED
    assert f.ap.rotor_effectiveness == (1.0, 1.0, 1.0, 0.8)
    worst = 0.0
    for _ in range(300):
        f.step(DT)
        worst = max(worst, float(np.linalg.norm(f.sim.pos_enu[0] - hold)))
    assert f.tilt_deg() < 10.0 and worst < 0.5, (f.tilt_deg(), worst)
    assert f.ap.armed and "Motor failure detected" not in f.texts(t0)  # the ESC still reports
    assert f.inject(MOTOR, OK, 1) == M.MAV_RESULT_ACCEPTED and f.ap.rotor_effectiveness == (1.0,) * 4
    f.step(2.0)
    assert float(np.linalg.norm(f.sim.pos_enu[0] - hold)) < 0.05


def test_healthy_rotors_keep_the_physics_bit_for_bit() -> None:
    def fly(eff: Iterable[float] | None) -> np.ndarray:
        sim = LockstepSim(SimConfig(n_vehicles=2, scenario=PAPER))
        if eff is not None:
            sim.set_rotor_effectiveness(None, list(eff))
        sim.set_armed(None, True)
        sim.set_setpoints(sim.pos_enu + np.array([0.5, -0.3, 1.5]), yaw_enu=np.array([0.4, -0.2]))
        sim.step(2.0)
        return np.concatenate([sim.pos_enu.ravel(), sim.R_enu_flu.ravel(), sim.omega_flu.ravel()])

    assert np.array_equal(fly(None), fly([1.0, 1.0, 1.0, 1.0]))
    assert not np.array_equal(fly(None), fly([1.0, 1.0, 0.9, 1.0]))


def test_rotor_effectiveness_outside_0_1_is_refused() -> None:
    sim = LockstepSim(SimConfig(n_vehicles=1, scenario=PAPER))
    for bad in ([1.1, 1, 1, 1], [math.nan, 1, 1, 1], [1, 1, 1], [-0.1, 1, 1, 1]):
        with pytest.raises(ValueError, match="effectiveness"):
            sim.set_rotor_effectiveness(0, bad)
    assert np.array_equal(sim.rotor_effectiveness, np.ones((1, 4)))


# --------------------------------------------------------------------------- GPS and position


def test_gps_off_loses_the_fix_then_the_position_and_the_vehicle_descends() -> None:
    f = Flight(EKF2_NOAID_TOUT=1_000_000)
    f.take_off()
    t0 = f.t
    assert f.inject(GPS, OFF) == M.MAV_RESULT_ACCEPTED
    f.step(1.05)
    gps = [m for t, m in f.msgs if t > t0 and m.get_type() == "GPS_RAW_INT"]
    assert gps and all(m.fix_type == M.GPS_FIX_TYPE_NO_FIX and m.satellites_visible == 0 for m in gps)
    health = f.request(M.MAVLINK_MSG_ID_SYS_STATUS).onboard_control_sensors_health
    assert not health & M.MAV_SYS_STATUS_SENSOR_GPS
    # Dead reckoning for EKF2_NOAID_TOUT, then PX4 sends no local or global position.
    assert f.sent("LOCAL_POSITION_NED", t0 + 1.0 + DT) == 0 and f.sent("LOCAL_POSITION_NED", t0) > 25
    f.step(1.0)
    assert f.sent("LOCAL_POSITION_NED", t0 + 1.0) == 0 and f.sent("GLOBAL_POSITION_INT", t0 + 1.0) == 0
    assert "Failsafe activated: no local position, switching to Descend" in f.texts(t0)
    assert f.ap.mode_name == "AUTO.LAND" and f.status() == M.MAV_STATE_CRITICAL
    assert f.result(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3) == M.MAV_RESULT_DENIED
    assert f.result(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_DENIED
    xy = np.array(f.sim.pos_enu[0][:2])
    f.until(lambda: not f.ap.armed, 10.0, "touch-down and disarm")
    assert float(np.linalg.norm(f.sim.pos_enu[0][:2] - xy)) < 0.3
    assert f.inject(GPS, OK) == M.MAV_RESULT_ACCEPTED
    t1 = f.t
    f.step(1.1)
    assert f.sent("LOCAL_POSITION_NED", t1) > 20 and f.last("GPS_RAW_INT").fix_type == M.GPS_FIX_TYPE_3D_FIX


def test_gps_back_before_touch_down_holds_where_the_vehicle_is() -> None:
    f = Flight(EKF2_NOAID_TOUT=500_000)
    f.take_off()
    assert f.inject(GPS, OFF) == M.MAV_RESULT_ACCEPTED
    f.until(lambda: f.ap.mode_name == "AUTO.LAND", 1.0, "Descend")
    f.step(0.5)
    assert f.inject(GPS, OK) == M.MAV_RESULT_ACCEPTED
    f.step(0.05)
    assert f.ap.mode_name == "AUTO.LOITER" and "Position estimate regained" in f.texts()
    f.step(0.5)
    assert f.status() == M.MAV_STATE_ACTIVE and f.ap.armed


# --------------------------------------------------------------------------- battery


def _battery(f: Flight) -> tuple[int, int, int]:
    sys_status, battery = f.request(M.MAVLINK_MSG_ID_SYS_STATUS), f.request(M.MAVLINK_MSG_ID_BATTERY_STATUS)
    assert battery.battery_remaining == sys_status.battery_remaining
    assert battery.voltages[0] == sys_status.voltage_battery and battery.voltages[1] == 0xFFFF
    return int(sys_status.battery_remaining), int(sys_status.voltage_battery), int(battery.charge_state)


def test_the_battery_drains_as_px4s_sitl_battery_and_warns_when_low() -> None:
    f = Flight(SIM_BAT_DRAIN=4.0, SIM_BAT_MIN_PCT=10.0)
    f.step(2.1)
    assert _battery(f) == (100, 16200, M.MAV_BATTERY_CHARGE_STATE_OK)
    f.take_off()
    f.step(2.5)
    remaining, mv, state = _battery(f)
    assert remaining == 10 and mv == round(4 * (3.6 + 0.1 * 0.45) * 1000)
    assert state == M.MAV_BATTERY_CHARGE_STATE_LOW
    assert f.texts().count("Low battery level, return advised") == 1
    assert f.ap.mode_name == "AUTO.LOITER" and f.status() == M.MAV_STATE_ACTIVE  # a warning only


def test_critical_battery_holds_then_returns_and_emergency_lands_by_com_low_bat_act_3() -> None:
    f = Flight(SIM_BAT_DRAIN=2.0, SIM_BAT_MIN_PCT=6.0, COM_LOW_BAT_ACT=3, COM_FAIL_ACT_T=1.0)
    f.take_off()
    f.until(lambda: f.ap.mode_name != "AUTO.LOITER", 5.0, "a battery failsafe")
    assert "Failsafe activated: critical battery level, entering Hold for 1 seconds" in f.texts()
    f.until(lambda: "AUTO.RTL" in f.modes(), 1.5, "Return after the hold")
    assert "Failsafe activated: critical battery level, switching to Return" in f.texts()
    f.step(0.6)
    assert f.status() == M.MAV_STATE_CRITICAL and _battery(f)[2] == M.MAV_BATTERY_CHARGE_STATE_CRITICAL
    health = f.request(M.MAVLINK_MSG_ID_SYS_STATUS).onboard_control_sensors_health
    assert not health & M.MAV_SYS_STATUS_SENSOR_BATTERY
    assert f.inject(BATTERY, OFF) == M.MAV_RESULT_ACCEPTED  # emptied: emergency
    # Already under a failsafe beyond Hold: Land at once, no second hold.
    f.step(0.05)
    assert "Failsafe activated: emergency battery level, switching to Land" in f.texts()
    assert f.ap.mode_name == "AUTO.LAND" and f.modes()[-2:] == ["AUTO.RTL", "AUTO.LAND"]
    f.step(0.6)
    assert _battery(f) == (0, 14400, M.MAV_BATTERY_CHARGE_STATE_EMERGENCY)
    f.until(lambda: not f.ap.armed, 10.0, "landed and disarmed")
    assert f.inject(BATTERY, OK) == M.MAV_RESULT_ACCEPTED
    f.step(2.1)
    assert _battery(f) == (100, 16200, M.MAV_BATTERY_CHARGE_STATE_OK)  # disarmed: a full pack again


def test_without_com_low_bat_act_an_empty_battery_only_warns() -> None:
    f = Flight()
    f.take_off()
    t0 = f.t
    assert f.inject(BATTERY, OFF) == M.MAV_RESULT_ACCEPTED
    f.step(0.1)
    assert f.texts(t0) == ["Emergency battery level, land immediately"]
    assert f.ap.mode_name == "AUTO.LOITER"


def test_an_operator_mode_change_ends_a_battery_failsafe() -> None:
    f = Flight(COM_LOW_BAT_ACT=2)
    f.take_off()
    assert f.inject(BATTERY, OFF) == M.MAV_RESULT_ACCEPTED
    f.step(0.1)
    assert f.ap.mode_name == "AUTO.LOITER" and f.status() == M.MAV_STATE_CRITICAL  # the 5 s hold
    assert f.result(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    f.step(0.1)
    assert f.status() == M.MAV_STATE_ACTIVE
    f.step(6.0)
    assert "switching to Land" not in " ".join(f.texts())


# --------------------------------------------------------------------------- links


def test_link_failures_give_the_node_its_loss_share_per_link() -> None:
    f = Flight(SIM_FAIL_LNK_PCT=30.0)
    assert f.ap.link_loss == (0.0, 0.0)
    assert f.inject(LINK, OFF, 1) == M.MAV_RESULT_ACCEPTED and f.ap.link_loss == (1.0, 0.0)
    assert f.inject(LINK, INTERMITTENT, 2) == M.MAV_RESULT_ACCEPTED and f.ap.link_loss == (1.0, 0.3)
    assert f.inject(LINK, OK, 0) == M.MAV_RESULT_ACCEPTED and f.ap.link_loss == (0.0, 0.0)
    assert passes_link_failure(command(INJECT, LINK, OK, 1))
    assert not passes_link_failure(command(INJECT, MOTOR, OK, 1))
    assert not passes_link_failure(command(M.MAV_CMD_NAV_LAND))


def _gcs_heartbeat() -> Any:
    return _from_gcs(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 M.MAV_STATE_ACTIVE, 3))


def test_the_ground_station_link_lost_runs_nav_dll_act_and_is_regained() -> None:
    f = Flight(NAV_DLL_ACT=2, COM_DL_LOSS_T=5, COM_FAIL_ACT_T=0.0)
    f.send(_gcs_heartbeat())
    f.take_off()
    f.send(_gcs_heartbeat())
    t0 = f.t
    f.until(lambda: "Connection to ground station lost" in f.texts(t0), 6.0, "link lost")
    assert f.t - t0 == pytest.approx(5.0, abs=0.05)
    f.step(0.05)
    assert "AUTO.RTL" in f.modes() and f.status() == M.MAV_STATE_CRITICAL
    assert "Failsafe activated: ground station link lost, switching to Return" in f.texts(t0)
    f.send(_gcs_heartbeat())
    f.step(0.05)
    assert "Data link regained" in f.texts(t0)


def test_without_nav_dll_act_the_link_loss_is_only_reported() -> None:
    f = Flight()
    f.send(_gcs_heartbeat())
    f.take_off()
    f.send(_gcs_heartbeat())
    f.step(10.5)
    assert "Connection to ground station lost" in f.texts() and f.ap.mode_name == "AUTO.LOITER"



# --------------------------------------------------------------------------- a real sitl-sim


class Texts:
    """Every STATUSTEXT a MAVSDK system receives, gathered in the background."""

    def __init__(self, tel: TelemetryAsync) -> None:
        self.seen: list[str] = []
        self._task = asyncio.ensure_future(self._gather(tel))

    async def _gather(self, tel: TelemetryAsync) -> None:
        async for st in tel.subscribe_status_text():
            self.seen.append(st.text)

    async def wait(self, part: str, timeout: float) -> None:
        async def scan() -> None:
            while not any(part in t for t in self.seen):
                await asyncio.sleep(0.05)

        try:
            await asyncio.wait_for(scan(), timeout)
        except TimeoutError:
            pytest.fail(f"no STATUSTEXT with {part!r} within {timeout} s; saw {self.seen}")

    def close(self) -> None:
        self._task.cancel()


async def _connect(sdk: Mavsdk, port: int, **params: float) -> tuple[Any, TelemetryAsync, Texts]:
    system = await connect_autopilot(sdk, port)
    tel = TelemetryAsync(system)
    texts = Texts(tel)
    par = ParamAsync(system)
    for name, value in params.items():
        if isinstance(value, int):
            await par.set_param_int(name, value)
        else:
            await par.set_param_float(name, value)
    await first(tel.subscribe_health(), lambda h: bool(h.is_armable and h.is_local_position_ok), 15, "health")
    return system, tel, texts


async def _take_off(system: Any, tel: TelemetryAsync, alt_m: float) -> None:
    act = ActionAsync(system)
    await act.set_takeoff_altitude(alt_m)
    await act.arm()
    await act.takeoff()
    await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20, "Hold after take-off")


async def _mavsdk_motor(port: int) -> dict[str, Any]:
    """MAVSDK's failure plugin stops motor 1 at 5 m: the fall, the tumble and the termination."""
    out: dict[str, Any] = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        system, tel, texts = await _connect(sdk, port)
        fail = FailureAsync(system)
        try:
            await fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
        except FailureError as exc:
            out["disabled"] = exc.result
        par = ParamAsync(system)
        await par.set_param_int("SYS_FAILURE_EN", 1)
        await par.set_param_int("CBRK_FLIGHTTERM", 0)
        fail.destroy()
        fail = FailureAsync(system)  # the plugin keeps what it read of SYS_FAILURE_EN: made anew
        for unit, ftype in ((FailureUnit.SENSOR_GYRO, FailureType.OFF), (FailureUnit.SYSTEM_MOTOR,
                                                                          FailureType.GARBAGE)):
            try:
                await fail.inject(unit, ftype, 1)
            except FailureError as exc:
                out.setdefault("unsupported", []).append(exc.result)
        await _take_off(system, tel, 5.0)
        high = await first(tel.subscribe_position(), lambda p: True, 5, "position")
        tilt = asyncio.ensure_future(first(tel.subscribe_attitude_euler(),
                                           lambda e: max(abs(e.roll_deg), abs(e.pitch_deg)) > 60.0, 5,
                                           "a tumble beyond 60 deg"))
        await fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
        await texts.wait("Motor failure detected", 3)
        await texts.wait("Critical failure detected: terminate flight", 5)
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MANUAL, 5, "terminated (MANUAL)")
        e = await tilt
        out["tilt_deg"] = max(abs(e.roll_deg), abs(e.pitch_deg))
        low = await first(tel.subscribe_position(), lambda p: p.relative_altitude_m < 0.2, 10, "the ground")
        out["fell_m"] = high.relative_altitude_m - low.relative_altitude_m
        await fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OK, 1)
        out["ok"] = True
        texts.close()
    return out


async def _mavsdk_gps(port: int) -> dict[str, Any]:
    """GPS off at 1.5 m: no fix, then no position and Descend to the ground; GPS OK brings the fix back."""
    out: dict[str, Any] = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        system, tel, texts = await _connect(sdk, port, SYS_FAILURE_EN=1, EKF2_NOAID_TOUT=500_000)
        fail = FailureAsync(system)
        await _take_off(system, tel, 1.5)
        await fail.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
        gps = await first(tel.subscribe_gps_info(), lambda g: g.fix_type == FixType.NO_FIX, 5, "no fix")
        out["satellites"] = gps.num_satellites
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 5, "Descend (AUTO.LAND)")
        await texts.wait("no local position", 3)
        await first(tel.subscribe_armed(), lambda a: not a, 15, "touch-down and disarm")
        await fail.inject(FailureUnit.SENSOR_GPS, FailureType.OK, 0)
        await first(tel.subscribe_gps_info(), lambda g: g.fix_type == FixType.FIX_3D, 5, "the fix back")
        texts.close()
    return out


async def _mavsdk_battery(port: int) -> dict[str, Any]:
    """A short simulated pack: low in flight; emptied, Land by COM_LOW_BAT_ACT; full once disarmed."""
    out: dict[str, Any] = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        system, tel, texts = await _connect(sdk, port, SYS_FAILURE_EN=1, SIM_BAT_DRAIN=2.0,
                                            SIM_BAT_MIN_PCT=10.0, COM_LOW_BAT_ACT=2, COM_FAIL_ACT_T=0.0)
        fail = FailureAsync(system)
        await _take_off(system, tel, 1.5)
        await texts.wait("Low battery level, return advised", 5)
        low = await first(tel.subscribe_battery(), lambda b: b.remaining_percent < 11, 5, "battery at 10 %")
        out["low_pct"] = low.remaining_percent
        await fail.inject(FailureUnit.SYSTEM_BATTERY, FailureType.OFF, 0)
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 5, "Land")
        await texts.wait("emergency battery level", 3)
        await first(tel.subscribe_armed(), lambda a: not a, 15, "landed and disarmed")
        await fail.inject(FailureUnit.SYSTEM_BATTERY, FailureType.OK, 0)
        full = await first(tel.subscribe_battery(), lambda b: b.remaining_percent > 99, 5, "a full pack")
        out["full_v"] = full.voltage_v
        texts.close()
    return out


def _pymavlink_link(sitl: SitlProcess, sysid: int) -> dict[str, Any]:
    """pymavlink on the GCS link of vehicle ``sysid``: denied, then off, mended, intermittent."""
    out: dict[str, Any] = {}
    c = sitl.gcs

    def inject(*p: float) -> int | None:
        send_command(c, sysid, INJECT, p)
        ack = recv_until(c, "COMMAND_ACK", lambda m: m.get_srcSystem() == sysid and m.command == INJECT, 2.0)
        return None if ack is None else int(ack.result)

    def count(seconds: float) -> int:
        n, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            m = c.recv_match(blocking=True, timeout=0.05)
            n += m is not None and m.get_srcSystem() == sysid
        return n

    assert heartbeat_of(c, sysid, timeout=15) is not None, f"no heartbeat from sysid {sysid}"
    out["disabled"] = inject(LINK, OFF, 2)
    c.mav.param_set_send(sysid, 1, b"SYS_FAILURE_EN", 1.0, M.MAV_PARAM_TYPE_REAL32)
    echo = recv_until(c, "PARAM_VALUE", lambda m: m.get_srcSystem() == sysid, 2.0)
    assert echo is not None and echo.param_id == "SYS_FAILURE_EN" and echo.param_value != 0
    out["healthy"] = count(2.0)
    out["off_ack"] = inject(LINK, OFF, 2)
    out["off"] = count(2.0)
    out["mended_ack"] = inject(LINK, OK, 2)  # through the failed link: the console's way in
    out["mended"] = count(2.0)
    out["intermittent_ack"] = inject(LINK, INTERMITTENT, 2)
    out["intermittent"] = count(2.0)
    # Each way loses half: a request is answered one time in four.
    answers, end = 0, time.monotonic() + 2.0
    for _ in range(40):
        c.mav.param_request_read_send(sysid, 1, b"SYS_FAILURE_EN", -1)
        answers += recv_until(c, "PARAM_VALUE", lambda m: m.get_srcSystem() == sysid, 0.02) is not None
    while time.monotonic() < end:
        answers += recv_until(c, "PARAM_VALUE", lambda m: m.get_srcSystem() == sysid, 0.05) is not None
    out["answered"] = answers
    out["last_ack"] = inject(LINK, OK, 2)
    return out


@pytest.mark.timeout(90)
def test_failures_through_mavsdk_and_pymavlink_on_a_real_sitl_sim() -> None:
    """Four vehicles of one sitl-sim at once: motor, GPS and battery by MAVSDK, the link by pymavlink."""
    with SitlProcess(4, listen_offboard=False) as sitl:
        async def main() -> list[Any]:
            link = asyncio.get_running_loop().run_in_executor(None, _pymavlink_link, sitl, 4)
            return list(await asyncio.gather(_mavsdk_motor(sitl.port(0)), _mavsdk_gps(sitl.port(1)),
                                             _mavsdk_battery(sitl.port(2)), link))

        motor, gps, battery, link = asyncio.run(main())
    share = link["intermittent"] / link["healthy"]
    print(f"FAILURES motor: fell {motor['fell_m']:.2f} m, tumbled to {motor['tilt_deg']:.0f} deg; battery "
          f"low at {battery['low_pct']:.0f} %; link: {link['healthy']} messages in 2 s healthy, "
          f"{link['off']} off, {link['mended']} mended, {link['intermittent']} intermittent ({share:.0%}), "
          f"{link['answered']} of 40 requests answered")

    # MAVSDK reads SYS_FAILURE_EN itself: DISABLED once it has, the vehicle's DENIED before (pymavlink
    # below sees the vehicle's answer alone).
    assert motor["disabled"] in (FailureResult.DISABLED, FailureResult.DENIED)
    assert motor["unsupported"] == [FailureResult.UNSUPPORTED, FailureResult.UNSUPPORTED]
    assert motor["fell_m"] > 4.0 and motor["tilt_deg"] > 60.0 and motor["ok"]
    assert gps["satellites"] == 0
    assert battery["low_pct"] == pytest.approx(10.0, abs=0.6) and battery["full_v"] == pytest.approx(16.2)
    assert link["disabled"] == M.MAV_RESULT_DENIED  # SYS_FAILURE_EN 0: the vehicle's own answer
    assert link["off_ack"] == link["mended_ack"] == link["intermittent_ack"] == M.MAV_RESULT_ACCEPTED
    assert link["off"] == 0 < link["healthy"]
    assert link["mended"] > 0.9 * link["healthy"]
    assert 0.35 < link["intermittent"] / link["healthy"] < 0.65, link
    assert 2 <= link["answered"] <= 20, link
    assert link["last_ack"] == M.MAV_RESULT_ACCEPTED
