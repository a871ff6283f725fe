"""pymavlink against sitl-sim in the big world: PX4's answers to what it lacks, GPS and IMU, yaw, goto.

Real MAVLink 2 over UDP loopback. One sitl-sim process with two vehicles in the ``big``
world (fenced at ±3 km): vehicle 1 stays on the ground (parameters, MAVFTP, logs,
refused commands, GPS_RAW_INT, HIGHRES_IMU), vehicle 2 flies (a heading reversal with a
velocity change, then goto tens of metres away). A second process in the paper world
refuses that goto at its 15 m fence.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import pytest
from sitl_helpers import MAV, SitlProcess, command, heartbeat_of, recv_until

from protocol.frames import enu_to_ned, ned_to_geodetic
from protocol.world import load_scenario
from sitl_sim.autopilot.services import FTP_ERR, FTP_OP

BIG = load_scenario("big")
NAN = math.nan


@pytest.fixture(scope="module")
def sitl() -> Iterator[SitlProcess]:
    with SitlProcess(2, args=["--scenario", "big"]) as s:
        for k in range(2):
            assert heartbeat_of(s.conns[k], k + 1, timeout=15) is not None, f"no heartbeat from sysid {k + 1}"
        yield s


def _from(sysid: int) -> Any:
    return lambda m: m.get_srcSystem() == sysid


# --------------------------------------------------------------------------- parameters


@pytest.mark.timeout(30)
def test_unknown_parameter_is_answered_by_param_error_as_px4(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    c.mav.param_request_read_send(1, 1, b"SENS_BOARD_ROT", -1)
    e = recv_until(c, "PARAM_ERROR", _from(1), timeout=2.0)
    assert e is not None, "no PARAM_ERROR for an unknown name"
    assert (e.param_id, e.param_index, e.error) == ("SENS_BOARD_ROT", -1, MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST)
    assert (e.target_system, e.target_component) == (c.mav.srcSystem, c.mav.srcComponent)
    c.mav.param_request_read_send(1, 1, b"", 9999)
    e = recv_until(c, "PARAM_ERROR", lambda m: _from(1)(m) and m.param_index == 9999, timeout=2.0)
    assert e is not None and e.param_id == "" and e.error == MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST
    c.mav.param_set_send(1, 1, b"BAT1_N_CELLS", 4.0, MAV.MAV_PARAM_TYPE_REAL32)
    e = recv_until(c, "PARAM_ERROR", lambda m: _from(1)(m) and m.param_id == "BAT1_N_CELLS", timeout=2.0)
    assert e is not None and e.error == MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST
    # a known one is still answered by PARAM_VALUE
    c.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    assert recv_until(c, "PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", timeout=2.0) is not None


# --------------------------------------------------------------------------- MAVFTP and logs


def _ftp(c: Any, seq: int, opcode: int, data: bytes = b"", size: int | None = None, session: int = 0) -> Any:
    n = len(data) if size is None else size
    payload = [seq & 0xFF, seq >> 8, session, opcode, n, 0, 0, 0, 0, 0, 0, 0]
    payload += list(data) + [0] * (251 - 12 - len(data))
    c.mav.file_transfer_protocol_send(0, 1, 1, payload)
    return recv_until(c, "FILE_TRANSFER_PROTOCOL",
                      lambda m: _from(1)(m) and (m.payload[0] | m.payload[1] << 8) == seq + 1, timeout=2.0)


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("opcode", "data", "size", "expect"), [
    (FTP_OP["OpenFileRO"], b"@PARAM/param.pck\0", None, (FTP_OP["Nak"], FTP_ERR["FailErrno"], 2)),
    (FTP_OP["ListDirectory"], b"/\0", None, (FTP_OP["Nak"], FTP_ERR["EOF"])),
    (FTP_OP["CalcFileCRC32"], b"/fs/microsd/x\0", None, (FTP_OP["Nak"], FTP_ERR["FailErrno"], 2)),
    (FTP_OP["CreateFile"], b"/x\0", None, (FTP_OP["Nak"], FTP_ERR["FileProtected"])),
    (FTP_OP["ReadFile"], b"", None, (FTP_OP["Nak"], FTP_ERR["InvalidSession"])),
    (FTP_OP["BurstReadFile"], b"", None, (FTP_OP["Nak"], FTP_ERR["InvalidSession"])),
    (FTP_OP["ResetSessions"], b"", None, (FTP_OP["Ack"],)),
    (200, b"", None, (FTP_OP["Nak"], FTP_ERR["UnknownCommand"])),
    (FTP_OP["OpenFileRO"], b"", 250, (FTP_OP["Nak"], FTP_ERR["InvalidDataSize"])),
], ids=["open-missing", "list-empty", "crc-missing", "create-refused", "read-no-session", "burst-no-session",
        "reset", "unknown-opcode", "size-too-big"])
def test_mavftp_is_answered_at_once_with_px4s_nak(sitl: SitlProcess, opcode: int, data: bytes,
                                                  size: int | None, expect: tuple[int, ...]) -> None:
    seq = 100 + opcode
    r = _ftp(sitl.conns[0], seq, opcode, data, size)
    assert r is not None, "no FTP reply"
    p = list(r.payload)
    assert r.target_system == sitl.conns[0].mav.srcSystem
    assert p[5] == opcode                    # req_opcode
    assert p[3] == expect[0]
    assert p[4] == len(expect) - 1 and tuple(p[12:12 + p[4]]) == expect[1:]


@pytest.mark.timeout(30)
def test_log_list_is_empty_as_px4_without_logs(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    c.mav.log_request_list_send(1, 1, 0, 0xFFFF)
    e = recv_until(c, "LOG_ENTRY", _from(1), timeout=2.0)
    assert e is not None
    assert (e.id, e.num_logs, e.last_log_num, e.size) == (0, 0, 0, 0)


# --------------------------------------------------------------------------- refused commands


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("cmd", "params", "expected"), [
    (MAV.MAV_CMD_PREFLIGHT_CALIBRATION, (1, 0, 0, 0, 0, 0, 0), MAV.MAV_RESULT_UNSUPPORTED),
    (MAV.MAV_CMD_REQUEST_CAMERA_INFORMATION, (1,), MAV.MAV_RESULT_UNSUPPORTED),
    (MAV.MAV_CMD_IMAGE_START_CAPTURE, (0, 1, 1), MAV.MAV_RESULT_UNSUPPORTED),
    (MAV.MAV_CMD_REQUEST_MESSAGE, (397,), MAV.MAV_RESULT_DENIED),       # COMPONENT_METADATA
    (MAV.MAV_CMD_REQUEST_MESSAGE, (395,), MAV.MAV_RESULT_DENIED),       # COMPONENT_INFORMATION
    (MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_CAMERA_INFORMATION,), MAV.MAV_RESULT_DENIED),
], ids=["calibration", "camera-info", "image-capture", "component-metadata", "component-information",
        "camera-information"])
def test_services_it_lacks_are_refused_at_once(sitl: SitlProcess, cmd: int, params: tuple[float, ...],
                                              expected: int) -> None:
    assert command(sitl.conns[0], 1, cmd, params) == expected


# --------------------------------------------------------------------------- GPS and IMU


@pytest.mark.timeout(30)
def test_gps_raw_int_streams_a_3d_fix_at_the_true_position(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    g = recv_until(c, "GPS_RAW_INT", _from(1), timeout=3.0)
    assert g is not None, "no GPS_RAW_INT stream"
    assert g.fix_type == MAV.GPS_FIX_TYPE_3D_FIX and g.satellites_visible >= 6
    o = BIG.origin
    lat, lon, alt = ned_to_geodetic(enu_to_ned(BIG.spawns[0]), o.lat_deg, o.lon_deg, o.alt_m)
    assert abs(g.lat - lat * 1e7) <= 2 and abs(g.lon - lon * 1e7) <= 2
    assert abs(g.alt - alt * 1000) <= 5
    # PX4's default rate: 1 Hz
    t0 = g.time_usec
    g2 = recv_until(c, "GPS_RAW_INT", _from(1), timeout=3.0)
    assert g2 is not None and 0.9e6 <= g2.time_usec - t0 <= 1.1e6


@pytest.mark.timeout(30)
def test_highres_imu_on_request_reads_gravity_at_rest_in_frd(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    assert recv_until(c, "HIGHRES_IMU", _from(1), timeout=1.5) is None      # off by default
    assert command(c, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (MAV.MAVLINK_MSG_ID_HIGHRES_IMU, 50_000)) == 0
    got: list[Any] = []
    assert recv_until(c, "HIGHRES_IMU", lambda m: _from(1)(m) and (got.append(m) or len(got) >= 10),
                      timeout=3.0) is not None
    m = got[-1]
    # at rest, level: the specific force is +g up, i.e. -g along FRD z; no rotation
    assert (m.xacc, m.yacc) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert m.zacc == pytest.approx(-9.81, abs=1e-3)
    assert (m.xgyro, m.ygyro, m.zgyro) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    # the field points north and down; heading east (ENU yaw 0) puts north on the body's left (-y FRD)
    assert m.ymag < -0.2 and m.zmag > 0.4 and abs(m.xmag) < 0.05
    assert m.pressure_alt == pytest.approx(BIG.origin.alt_m, abs=0.01) and 900.0 < m.abs_pressure < 1013.25
    assert (got[-1].time_usec - got[0].time_usec) / (len(got) - 1) == pytest.approx(50_000, rel=0.1)
    assert command(c, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (MAV.MAVLINK_MSG_ID_HIGHRES_IMU, -1)) == 0


# --------------------------------------------------------------------------- heading reversal and goto


class Streamer:
    """Sends one setpoint message every 50 ms while a wait runs (``each`` callback)."""

    def __init__(self, conn: Any, make: Any) -> None:
        self.conn, self.make, self.n = conn, make, 0

    def __call__(self) -> None:
        self.n += 1
        if self.n % 2 == 0:
            self.conn.mav.send(self.make())


def _target(sysid: int, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
            yaw_ned: float) -> Any:
    return MAV.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, MAV.MAV_FRAME_LOCAL_NED, mask, *pos, *vel, 0, 0, 0, yaw_ned, 0)


def _yaw_err(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


@pytest.mark.timeout(120)
def test_heading_reversal_with_a_velocity_change_then_goto_tens_of_metres(sitl: SitlProcess) -> None:
    c = sitl.conns[1]
    hx, hy, _ = BIG.spawns[1]
    up = Streamer(c, lambda: _target(2, 0x09F8, (hy, hx, -5.0), (0, 0, 0), math.radians(90)))
    recv_until(c, "HEARTBEAT", lambda m: False, timeout=0.3, each=up)
    assert command(c, 2, MAV.MAV_CMD_DO_SET_MODE, (1, 6, 0), each=up) == 0
    assert command(c, 2, MAV.MAV_CMD_COMPONENT_ARM_DISARM, (1,), each=up) == 0
    assert recv_until(c, "LOCAL_POSITION_NED", lambda m: _from(2)(m) and abs(m.z + 5.0) < 0.05
                      and abs(m.vz) < 0.05, timeout=20, each=up) is not None
    assert recv_until(c, "ATTITUDE", lambda m: _from(2)(m) and _yaw_err(m.yaw, math.radians(90)) < 0.01,
                      timeout=20, each=up) is not None
    # south at 3 m/s facing west: a 180° heading step with the velocity change, altitude held by position
    south_west = Streamer(c, lambda: _target(2, 0x09C3, (0.0, 0.0, -5.0), (-3.0, 0.0, 0.0),
                                             math.radians(270)))
    downs: list[float] = []

    def settled(m: Any) -> bool:
        if not _from(2)(m):
            return False
        if m.get_type() == "LOCAL_POSITION_NED":
            downs.append(m.z)
            return False
        return _yaw_err(m.yaw, math.radians(270)) < math.radians(1)

    assert recv_until(c, ["LOCAL_POSITION_NED", "ATTITUDE"], settled, timeout=20, each=south_west) is not None
    lpn = recv_until(c, "LOCAL_POSITION_NED", lambda m: _from(2)(m) and abs(m.vx + 3.0) < 0.05, timeout=10,
                     each=south_west)
    assert lpn is not None and abs(lpn.vy) < 0.05
    assert max(downs) < -5.0 + 0.3, max(downs)            # never more than 0.3 m below 5 m
    # Hold, then goto 40 m north-east of home at 10 m: inside the big world's fence
    assert command(c, 2, MAV.MAV_CMD_DO_SET_MODE, (1, 4, 3)) == 0
    o = BIG.origin
    goal_ned = (hy + 30.0, hx + 30.0, -10.0)
    lat, lon, alt = ned_to_geodetic(goal_ned, o.lat_deg, o.lon_deg, o.alt_m)
    assert command(c, 2, MAV.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, float(lat), float(lon), float(alt))) == 0
    at = recv_until(c, "LOCAL_POSITION_NED",
                    lambda m: _from(2)(m) and math.dist((m.x, m.y, m.z), goal_ned) < 0.5, timeout=60)
    assert at is not None, "goto never arrived"
    assert command(c, 2, MAV.MAV_CMD_NAV_LAND, ()) == 0


@pytest.mark.timeout(60)
def test_the_same_goto_is_refused_at_the_paper_fence() -> None:
    paper = load_scenario("paper")
    with SitlProcess(1) as s:
        c = s.conns[0]
        assert heartbeat_of(c, 1, timeout=15) is not None
        assert command(c, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == 0
        assert command(c, 1, MAV.MAV_CMD_NAV_TAKEOFF, ()) == 0
        assert recv_until(c, "LOCAL_POSITION_NED", lambda m: m.z < -2.0, timeout=20) is not None
        hx, hy, _ = paper.spawns[0]
        o = paper.origin
        lat, lon, alt = ned_to_geodetic((hy + 30.0, hx + 30.0, -10.0), o.lat_deg, o.lon_deg, o.alt_m)
        assert command(c, 1, MAV.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, float(lat), float(lon), float(alt))) \
            == MAV.MAV_RESULT_DENIED
