"""pymavlink against sitl-sim, one microservice at a time (real MAVLink 2 over UDP loopback).

One sitl-sim process with three vehicles serves the module: vehicle 1 stays on
the ground (commands, parameters, telemetry), vehicle 2 flies the offboard and
failsafe tests, vehicle 3 the NED-frame and geofence tests.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from conftest import wait_for
from sitl_helpers import (
    MAV,
    SitlProcess,
    ack_of,
    command,
    heartbeat_of,
    recv_until,
    send_command,
    statustexts,
)

from protocol.frames import ned_to_enu, ned_to_geodetic, quat_to_euler
from protocol.mavlink import px4_custom_mode
from protocol.world import load_scenario
from sitl_sim.params import decode_wire

SCN = load_scenario("paper")
HOME = [tuple(s) for s in SCN.spawns[:3]]
NAN = math.nan


@pytest.fixture(scope="module")
def sitl() -> Iterator[SitlProcess]:
    with SitlProcess(3, listen_gcs=True) as s:
        for k in range(3):
            assert heartbeat_of(s.conns[k], k + 1, timeout=15) is not None, f"no heartbeat from sysid {k + 1}"
        yield s


def collect(conn: Any, types: str | list[str], duration: float, each: Any = None) -> list[Any]:
    """Every message of ``types`` received during ``duration`` s."""
    got: list[Any] = []
    recv_until(conn, types, lambda m: bool(got.append(m)), timeout=duration, each=each)
    return got


def params_of(conn: Any, sysid: int, timeout: float = 3.0) -> dict[int, Any]:
    """Every PARAM_VALUE of one PARAM_REQUEST_LIST, by index."""
    conn.mav.param_request_list_send(sysid, 1)
    got: dict[int, Any] = {}
    deadline = time.monotonic() + timeout
    count = None
    while time.monotonic() < deadline and (count is None or len(got) < count):
        m = recv_until(conn, "PARAM_VALUE", lambda m: m.get_srcSystem() == sysid, timeout=0.5)
        if m is not None:
            got[m.param_index] = m
            count = m.param_count
    return got


def param_set(conn: Any, sysid: int, name: str, value: float, ptype: int = MAV.MAV_PARAM_TYPE_REAL32) -> Any:
    conn.mav.param_set_send(sysid, 1, name.encode(), value, ptype)
    return recv_until(conn, "PARAM_VALUE", lambda m: m.param_id == name, timeout=2.0)


# --------------------------------------------------------------------------- heartbeat and commands


@pytest.mark.timeout(60)
def test_heartbeat_is_px4_quadrotor_from_compid_1(sitl: SitlProcess) -> None:
    m = recv_until(sitl.conns[0], "HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout=3)
    assert m is not None
    assert m.get_srcComponent() == 1
    assert (m.autopilot, m.type) == (MAV.MAV_AUTOPILOT_PX4, MAV.MAV_TYPE_QUADROTOR)
    assert m.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert m.custom_mode == px4_custom_mode(4, 3)  # AUTO.LOITER
    # the GCS link carries every vehicle's heartbeat to one port, as PX4 SITL's 14550
    seen = set()
    recv_until(sitl.gcs, "HEARTBEAT", lambda m: seen.add(m.get_srcSystem()) or seen >= {1, 2, 3}, timeout=5)
    assert seen >= {1, 2, 3}


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("cmd", "params", "expected"), [
    (31010, (), MAV.MAV_RESULT_UNSUPPORTED),                                      # MAV_CMD_USER_1
    (MAV.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1,), MAV.MAV_RESULT_UNSUPPORTED),
    (MAV.MAV_CMD_COMPONENT_ARM_DISARM, (NAN,), MAV.MAV_RESULT_DENIED),            # NaN: neither 0 nor 1
    (MAV.MAV_CMD_COMPONENT_ARM_DISARM, (0,), MAV.MAV_RESULT_ACCEPTED),            # disarm when disarmed
    (MAV.MAV_CMD_DO_SET_MODE, (1, 3, 0), MAV.MAV_RESULT_DENIED),                  # POSCTL needs RC
    (MAV.MAV_CMD_DO_SET_MODE, (1, 4, 4), MAV.MAV_RESULT_DENIED),                  # no mission
    (MAV.MAV_CMD_DO_SET_MODE, (0, 4, 3), MAV.MAV_RESULT_DENIED),                  # no custom-mode flag
    (MAV.MAV_CMD_DO_SET_MODE, (NAN, NAN, NAN), MAV.MAV_RESULT_DENIED),
    (MAV.MAV_CMD_DO_SET_MODE, (1, 4, 3), MAV.MAV_RESULT_ACCEPTED),                # Hold
    (MAV.MAV_CMD_DO_SET_MODE, (1, 6, 0), MAV.MAV_RESULT_TEMPORARILY_REJECTED),    # offboard, no stream
    (MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH, (), MAV.MAV_RESULT_DENIED),                # not flying
    (MAV.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, NAN, NAN, NAN), MAV.MAV_RESULT_TEMPORARILY_REJECTED),
    (MAV.MAV_CMD_REQUEST_MESSAGE, (NAN,), MAV.MAV_RESULT_DENIED),
    (MAV.MAV_CMD_REQUEST_MESSAGE, (9999,), MAV.MAV_RESULT_DENIED),
    (MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (MAV.MAVLINK_MSG_ID_ATTITUDE, NAN), MAV.MAV_RESULT_DENIED),
    (MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (MAV.MAVLINK_MSG_ID_COMMAND_ACK, 1e5), MAV.MAV_RESULT_DENIED),
    (MAV.MAV_CMD_NAV_TAKEOFF, (NAN, NAN, NAN, NAN, NAN, NAN, 1e5), MAV.MAV_RESULT_DENIED),  # above fence
])
def test_command_ack_codes(sitl: SitlProcess, cmd: int, params: tuple[float, ...], expected: int) -> None:
    assert command(sitl.conns[0], 1, cmd, params) == expected


@pytest.mark.timeout(60)
def test_refused_commands_changed_nothing(sitl: SitlProcess) -> None:
    hb = heartbeat_of(sitl.conns[0], 1, timeout=3)
    assert hb is not None and (hb.mode, hb.armed) == ("AUTO.LOITER", False)


@pytest.mark.timeout(60)
def test_command_int_unknown_is_unsupported(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    c.mav.command_int_send(1, 1, MAV.MAV_FRAME_GLOBAL, 31011, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)
    ack = ack_of(c, 31011)
    assert ack is not None and ack.result == MAV.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (c.mav.srcSystem, c.mav.srcComponent)


@pytest.mark.timeout(60)
def test_messages_for_another_system_or_component_are_ignored(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    send_command(c, 7, MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,))
    send_command(c, 1, MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,), compid=42)
    c.mav.param_request_read_send(9, 1, b"MAV_SYS_ID", -1)
    assert ack_of(c, MAV.MAV_CMD_REQUEST_MESSAGE, timeout=1.0) is None
    assert recv_until(c, "PARAM_VALUE", timeout=0.5) is None
    # the same request, addressed to the vehicle, is answered
    assert command(c, 1, MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)) == 0


@pytest.mark.timeout(60)
def test_request_message_autopilot_version_and_home(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    assert command(c, 1, MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)) == 0
    av = recv_until(c, "AUTOPILOT_VERSION", timeout=2)
    assert av is not None
    for bit in (MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT, MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
                MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2):
        assert av.capabilities & bit
    assert command(c, 1, MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,)) == 0
    assert recv_until(c, "AUTOPILOT_VERSION", timeout=2) is not None
    assert command(c, 1, MAV.MAV_CMD_GET_HOME_POSITION) == 0
    home = recv_until(c, "HOME_POSITION", timeout=2)
    assert home is not None
    x, y, z = ned_to_enu((home.x, home.y, home.z))
    assert (x, y, z) == pytest.approx(HOME[0], abs=1e-3)
    lat, lon, alt = ned_to_geodetic((home.x, home.y, home.z), SCN.origin.lat_deg, SCN.origin.lon_deg,
                                    SCN.origin.alt_m)
    assert home.latitude == round(lat * 1e7) and home.longitude == round(lon * 1e7)
    assert home.altitude == round(alt * 1000)


@pytest.mark.timeout(60)
def test_set_and_get_message_interval(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    lpn = MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert command(c, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (lpn, 200_000)) == 0
    assert command(c, 1, MAV.MAV_CMD_GET_MESSAGE_INTERVAL, (lpn,)) == 0
    mi = recv_until(c, "MESSAGE_INTERVAL", lambda m: m.message_id == lpn, timeout=2)
    assert mi is not None and mi.interval_us == 200_000
    # 5 Hz measured on the vehicle's own clock (time_boot_ms), not on ours
    stamps = [m.time_boot_ms for m in collect(c, "LOCAL_POSITION_NED", 1.2) if m.get_srcSystem() == 1]
    stamps = stamps[-4:]
    assert np.diff(stamps) == pytest.approx([200, 200, 200], abs=15)
    assert command(c, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (lpn, -1)) == 0
    recv_until(c, "LOCAL_POSITION_NED", timeout=0.3)
    assert recv_until(c, "LOCAL_POSITION_NED", lambda m: m.get_srcSystem() == 1, timeout=1.0) is None
    assert command(c, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (lpn, 0)) == 0  # back to the default
    assert recv_until(c, "LOCAL_POSITION_NED", lambda m: m.get_srcSystem() == 1, timeout=1.0) is not None


# --------------------------------------------------------------------------- parameters


@pytest.mark.timeout(60)
def test_parameter_list_is_stable_and_int_params_bytewise(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    first = params_of(c, 1)
    second = params_of(c, 1)
    assert first, "no PARAM_VALUE"
    count = next(iter(first.values())).param_count
    assert sorted(first) == list(range(count)) == sorted(second)
    assert [first[i].param_id for i in range(count)] == [second[i].param_id for i in range(count)]
    names = [first[i].param_id for i in range(count)]
    assert names == sorted(names)
    for required in ("MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_DISARM_LAND", "MAV_SYS_ID"):
        assert required in names
    by_name = {m.param_id: m for m in first.values()}
    sysid = by_name["MAV_SYS_ID"]
    assert sysid.param_type == MAV.MAV_PARAM_TYPE_INT32
    assert decode_wire(sysid.param_value, sysid.param_type) == 1.0
    assert by_name["COM_OF_LOSS_T"].param_type == MAV.MAV_PARAM_TYPE_REAL32
    assert by_name["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    # read by index and by name
    c.mav.param_request_read_send(1, 1, b"", names.index("MIS_TAKEOFF_ALT"))
    m = recv_until(c, "PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", timeout=2)
    assert m is not None and m.param_value == pytest.approx(2.5)
    c.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    assert recv_until(c, "PARAM_VALUE", timeout=0.7) is None


@pytest.mark.timeout(60)
def test_param_set_echoes_and_refuses_bad_values(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    m = param_set(c, 1, "MIS_TAKEOFF_ALT", 3.25)
    assert m is not None and m.param_value == pytest.approx(3.25)
    m = param_set(c, 1, "MIS_TAKEOFF_ALT", -5.0)   # below the range: echoes the unchanged value
    assert m is not None and m.param_value == pytest.approx(3.25)
    # and explains the refusal in a STATUSTEXT that follows the echo
    assert statustexts(c, "MIS_TAKEOFF_ALT = -5: outside [0, 80]", timeout=2) is not None
    m = param_set(c, 1, "MIS_TAKEOFF_ALT", NAN)
    assert m is not None and m.param_value == pytest.approx(3.25)
    m = param_set(c, 1, "MAV_SYS_ID", 9.0)         # read-only
    assert m is not None and decode_wire(m.param_value, m.param_type) == 1.0
    m = param_set(c, 1, "COM_OBL_ACT", 1.0)        # an INT32 set from a plain REAL32 value
    assert m is not None and decode_wire(m.param_value, m.param_type) == 1.0
    m = param_set(c, 1, "COM_OBL_ACT", 0.5)        # not an integer
    assert m is not None and decode_wire(m.param_value, m.param_type) == 1.0
    assert param_set(c, 1, "COM_OBL_ACT", 0.0) is not None
    assert param_set(c, 1, "MIS_TAKEOFF_ALT", 99.0).param_value == pytest.approx(3.25)
    c.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, MAV.MAV_PARAM_TYPE_REAL32)
    got = collect(c, ["PARAM_VALUE", "STATUSTEXT"], 1.0)
    assert not [m for m in got if m.get_type() == "PARAM_VALUE"]
    assert any("unknown parameter NO_SUCH_PARAM" in m.text for m in got if m.get_type() == "STATUSTEXT")
    assert param_set(c, 1, "MIS_TAKEOFF_ALT", 2.5) is not None


# --------------------------------------------------------------------------- telemetry


@pytest.mark.timeout(60)
def test_telemetry_in_the_shared_fleet_frame(sitl: SitlProcess) -> None:
    c = sitl.conns[0]

    def of1(t: str) -> Any:
        m = recv_until(c, t, lambda m: m.get_srcSystem() == 1, timeout=3)
        assert m is not None, t
        return m

    lpn = of1("LOCAL_POSITION_NED")
    assert tuple(ned_to_enu((lpn.x, lpn.y, lpn.z))) == pytest.approx(HOME[0], abs=0.01)
    gpi = of1("GLOBAL_POSITION_INT")
    lat, lon, _ = ned_to_geodetic((lpn.x, lpn.y, lpn.z), SCN.origin.lat_deg, SCN.origin.lon_deg,
                                  SCN.origin.alt_m)
    assert gpi.lat == pytest.approx(lat * 1e7, abs=2) and gpi.lon == pytest.approx(lon * 1e7, abs=2)
    assert gpi.relative_alt == pytest.approx(0, abs=20)
    q = of1("ATTITUDE_QUATERNION")
    quat = np.array([q.q1, q.q2, q.q3, q.q4])
    assert np.linalg.norm(quat) == pytest.approx(1.0, abs=1e-6)
    att = of1("ATTITUDE")
    assert (att.roll, att.pitch, att.yaw) == pytest.approx(tuple(quat_to_euler(quat)), abs=1e-3)
    ss = of1("SYS_STATUS")
    for bit in (MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO, MAV.MAV_SYS_STATUS_SENSOR_GPS,
                MAV.MAV_SYS_STATUS_PREARM_CHECK):
        assert ss.onboard_control_sensors_present & bit and ss.onboard_control_sensors_health & bit
    es = of1("EXTENDED_SYS_STATE")
    assert es.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND


# --------------------------------------------------------------------------- offboard and failsafe


class Streamer:
    """Sends one setpoint message every 50 ms while a wait runs (``each`` callback)."""

    def __init__(self, conn: Any, msg_factory: Any) -> None:
        self.conn = conn
        self.factory = msg_factory
        self.last_sent = 0.0

    def __call__(self) -> None:
        now = time.monotonic()
        if now - self.last_sent >= 0.05:
            self.conn.mav.send(self.factory())
            self.last_sent = now


def ned_setpoint(sysid: int, north: float, east: float, down: float, yaw: float = NAN) -> Any:
    m = 0x09F8 | (0x400 if math.isnan(yaw) else 0)
    return MAV.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, MAV.MAV_FRAME_LOCAL_NED, m, north, east, down, 0, 0, 0, 0, 0, 0,
        0.0 if math.isnan(yaw) else yaw, 0)


def ned_velocity(sysid: int, vn: float, ve: float, vd: float, yaw: float) -> Any:
    return MAV.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, MAV.MAV_FRAME_LOCAL_NED, 0x09C7, 0, 0, 0, vn, ve, vd, 0, 0, 0, yaw, 0)


@pytest.mark.timeout(60)
def test_offboard_refused_without_a_valid_stream(sitl: SitlProcess) -> None:
    c = sitl.conns[1]
    assert command(c, 2, MAV.MAV_CMD_DO_SET_MODE, (1, 6, 0)) == MAV.MAV_RESULT_TEMPORARILY_REJECTED
    # a stream of non-finite setpoints is no stream
    bad = Streamer(c, lambda: ned_setpoint(2, NAN, 0.0, -2.0))
    recv_until(c, "HEARTBEAT", lambda m: False, timeout=0.3, each=bad)
    assert command(c, 2, MAV.MAV_CMD_DO_SET_MODE, (1, 6, 0), each=bad) == MAV.MAV_RESULT_TEMPORARILY_REJECTED
    assert heartbeat_of(c, 2, timeout=2).mode == "AUTO.LOITER"


@pytest.mark.timeout(60)
def test_offboard_loss_failsafe_hold_then_land(sitl: SitlProcess) -> None:
    c = sitl.conns[1]
    assert param_set(c, 2, "COM_FAIL_ACT_T", 1.0).param_value == pytest.approx(1.0)
    hx, hy, _ = HOME[1]
    good = Streamer(c, lambda: ned_setpoint(2, hy, hx, -1.5))
    recv_until(c, "HEARTBEAT", lambda m: False, timeout=0.2, each=good)
    assert command(c, 2, MAV.MAV_CMD_DO_SET_MODE, (1, 6, 0), each=good) == MAV.MAV_RESULT_ACCEPTED
    assert command(c, 2, MAV.MAV_CMD_COMPONENT_ARM_DISARM, (1,), each=good) == MAV.MAV_RESULT_ACCEPTED
    assert heartbeat_of(c, 2, lambda i: i.mode == "OFFBOARD" and i.armed, timeout=3, each=good) is not None
    up = recv_until(c, "LOCAL_POSITION_NED", lambda m: m.get_srcSystem() == 2 and m.z < -1.2, timeout=10,
                    each=good)
    assert up is not None
    # the stream stops here
    text = statustexts(c, "Failsafe: offboard lost", timeout=5)
    assert text is not None
    m = re.search(r"Hold at t=([\d.]+) s, last setpoint t=([\d.]+) s \(COM_OF_LOSS_T ([\d.]+) s\)", text)
    assert m is not None, text
    t_fs, t_last, loss_t = map(float, m.groups())
    assert loss_t == 1.0
    assert loss_t < t_fs - t_last <= loss_t + 0.1
    assert heartbeat_of(c, 2, lambda i: i.mode == "AUTO.LOITER", timeout=2) is not None
    assert statustexts(c, "Failsafe: landing", timeout=3) is not None
    assert heartbeat_of(c, 2, lambda i: i.mode == "AUTO.LAND", timeout=2) is not None
    assert heartbeat_of(c, 2, lambda i: not i.armed, timeout=15) is not None


# --------------------------------------------------------------------------- frames and geofence


@pytest.mark.timeout(60)
def test_enu_point_through_ned_messages_then_geofence_and_contact(sitl: SitlProcess) -> None:
    c = sitl.conns[2]
    # ENU goal (x east, y north, z up) = (-1.0, 2.5, 2.0), facing north (ENU yaw pi/2).
    # Written by hand in NED: north = 2.5, east = -1.0, down = -2.0, yaw 0 (north).
    goal = Streamer(c, lambda: ned_setpoint(3, 2.5, -1.0, -2.0, yaw=0.0))
    recv_until(c, "HEARTBEAT", lambda m: False, timeout=0.2, each=goal)
    assert command(c, 3, MAV.MAV_CMD_DO_SET_MODE, (1, 6, 0), each=goal) == 0
    assert command(c, 3, MAV.MAV_CMD_COMPONENT_ARM_DISARM, (1,), each=goal) == 0

    def at(n: float, e: float, d: float, tol: float) -> Any:
        return lambda m: (m.get_srcSystem() == 3 and math.dist((m.x, m.y, m.z), (n, e, d)) < tol
                          and abs(m.vx) < 0.05)

    lpn = recv_until(c, "LOCAL_POSITION_NED", at(2.5, -1.0, -2.0, 0.05), timeout=20, each=goal)
    assert lpn is not None
    # facing north: NED yaw 0 (the heading started at ENU yaw 0, east, i.e. NED pi/2)
    att = recv_until(c, "ATTITUDE", lambda m: m.get_srcSystem() == 3 and abs(m.yaw) < 0.02, timeout=15,
                     each=goal)
    assert att is not None

    # outside the geofence (x east = 50 m): clamped inside the fence at x = 10 m, never beyond
    fence_x = SCN.workspace.max[0]
    far = Streamer(c, lambda: ned_setpoint(3, 2.5, 50.0, -2.0, yaw=0.0))
    easts: list[float] = []

    def settled_at_fence(m: Any) -> bool:
        if m.get_srcSystem() != 3:
            return False
        easts.append(m.y)
        return abs(m.y - fence_x) < 0.5 and abs(m.vy) < 0.02

    assert recv_until(c, "LOCAL_POSITION_NED", settled_at_fence, timeout=20, each=far) is not None
    assert max(easts) < fence_x
    # a velocity setpoint pushing east through the fence is stopped at it
    push = Streamer(c, lambda: ned_velocity(3, 0.0, 2.0, 0.0, yaw=0.0))
    easts += [m.y for m in collect(c, "LOCAL_POSITION_NED", 2.0, each=push) if m.get_srcSystem() == 3]
    assert max(easts) < fence_x

    # into the side of the box at (6, 0): the contact is reported (STATUSTEXT and log), not passed silently
    graze = Streamer(c, lambda: ned_setpoint(3, 1.0, 6.0, -2.0, yaw=0.0))
    text = statustexts(c, "Contact: obstacle", timeout=15, each=graze)
    assert text is not None and "obstacles[4]" in text
    wait_for(lambda: "Contact: obstacle" in sitl.stderr(), 5, what="the contact in the log")
    # back out: the end of the contact is reported with its deepest penetration
    away = Streamer(c, lambda: ned_setpoint(3, 2.0, 6.0, -2.0, yaw=0.0))
    text = statustexts(c, "Contact: obstacle_left", timeout=10, each=away)
    assert text is not None and "obstacles[4]" in text and "deepest" in text
    assert command(c, 3, MAV.MAV_CMD_NAV_LAND, (), each=away) == 0
    assert heartbeat_of(c, 3, lambda i: i.mode == "AUTO.LAND", timeout=3) is not None
