"""The modes a MAVSDK user reaches, flown by a real sitl-sim over UDP loopback.

One sitl-sim process, three vehicles. With the native MAVSDK 4.x binding, concurrently:

- vehicle 1: POSCTL refused while no MANUAL_CONTROL arrives; then position control by
  MANUAL_CONTROL (``manual_control`` plugin): the vehicle moves along its heading under the
  forward stick and holds when the sticks centre; then an orbit of a point
  (``action.do_orbit``), its radius and speed measured;
- vehicle 2: Follow-Me refused on the ground, entered without a target (the vehicle holds
  and says so), then following the scenario's moving target, whose positions the client
  computes from the same target model (``sitl_sim.target.TargetPath``), as a field ground
  station would from a tracker, and feeds with ``follow_me.set_target_location``; the
  horizontal distance kept is measured against ``FLW_TGT_DST``.

With pymavlink, vehicle 3 over the GCS link: COMMAND_INT round trips (takeoff, orbit with
the centre unset and the altitude AMSL, DO_SET_HOME) and the refusals: a positional command
in a local frame, PX4's NaN-as-integer check, an orbit radius outside the geofence, POSCTL
without MANUAL_CONTROL and with garbage sticks, a garbage FOLLOW_TARGET.
The same behaviour in detail, without sockets: tests/test_sitl_modes_lockstep.py. The contract:
docs/architecture.md, MAVLink contract (orbit, Follow-Me, manual control, commands); the figures
printed: docs/benchmarks.md, "Orbit, Follow-Me and manual control".
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from sitl_helpers import MAV, SitlProcess, connect_autopilot, first, heartbeat_of, recv_until, statustexts

from protocol.frames import enu_to_ned, ned_to_enu
from protocol.mavlink import connect
from protocol.world import load_scenario
from sitl_sim.target import TargetPath

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync, OrbitYawBehavior  # noqa: E402
from mavsdk.asyncio.plugins.follow_me import Config, FollowMeAsync, FollowMeError, TargetLocation  # noqa: E402
from mavsdk.asyncio.plugins.manual_control import ManualControlAsync, ManualControlError  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

SCN = load_scenario("paper")
ORBIT_CENTER_ENU = (3.2, 2.2, 3.5)
ORBIT_RADIUS_M, ORBIT_SPEED_M_S = 1.8, 1.3  # 41 deg/s: the heading keeps up (MPC_YAWRAUTO_MAX 45)
FOLLOW_DISTANCE_M = 3.0
FOLLOW_SETTLE_S, FOLLOW_MEASURE_S = 6.0, 8.0


def lla(p_enu: tuple[float, float, float]) -> tuple[float, float, float]:
    """Latitude, longitude deg and altitude m AMSL of a fleet-frame point (ENU, m)."""
    return SCN.origin.geodetic(p_enu)


def enu(pv: Any) -> np.ndarray:
    p = pv.position
    return np.asarray(ned_to_enu((p.north_m, p.east_m, p.down_m)))


@pytest.fixture(scope="module")
def sitl() -> Iterator[SitlProcess]:
    with SitlProcess(3, listen_offboard=False, listen_gcs=False) as s:
        yield s


async def mavsdk_system(sdk: Mavsdk, port: int) -> tuple[Any, TelemetryAsync, ActionAsync]:
    system = await connect_autopilot(sdk, port)
    tel, act = TelemetryAsync(system), ActionAsync(system)
    await first(tel.subscribe_health(), lambda h: bool(h.is_armable and h.is_global_position_ok), 15,
                "health ok")
    return system, tel, act


async def take_off(tel: TelemetryAsync, act: ActionAsync) -> None:
    await act.arm()
    await act.takeoff()
    await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20, "Hold after takeoff")


async def settle(tel: TelemetryAsync, seconds: float) -> np.ndarray:
    """The positions (ENU, m) the vehicle reports over the next ``seconds``."""
    gen = tel.subscribe_position_velocity_ned()
    out = []
    end = time.monotonic() + seconds
    async for pv in gen:
        out.append(enu(pv))
        if time.monotonic() >= end:
            break
    await gen.aclose()
    return np.array(out)


async def manual_and_orbit(port: int) -> dict[str, Any]:
    """Vehicle 1: POSCTL refused without sticks, flown by sticks, then an orbit."""
    out: dict[str, Any] = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        system, tel, act = await mavsdk_system(sdk, port)
        man = ManualControlAsync(system)
        await take_off(tel, act)
        # Sticks sent once, then silent: MAVSDK has an input, the vehicle has no RC.
        await man.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
        await asyncio.sleep(0.7)  # time passing, not a wait: the one input grows older than COM_RC_LOSS_T
        try:
            await man.start_position_control()
            out["posctl_without_sticks"] = "accepted"
        except ManualControlError as exc:
            out["posctl_without_sticks"] = exc.result.name

        stick = [0.0, 0.0, 0.5, 0.0]
        stop = asyncio.Event()

        async def stream() -> None:
            while not stop.is_set():
                await man.set_manual_control_input(*stick)
                await asyncio.sleep(0.05)

        await man.set_manual_control_input(*stick)  # sent before the mode change, on the same link
        streamer = asyncio.create_task(stream())
        await man.start_position_control()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.POSCTL, 5, "POSCTL")
        heading = await first(tel.subscribe_heading(), lambda h: True, 5, "heading")
        start = (await settle(tel, 0.1))[-1]
        stick[0] = 0.5  # half forward
        moved = (await settle(tel, 1.5))[-1] - start
        stick[0] = 0.0
        await settle(tel, 2.0)  # braking
        held = await settle(tel, 1.0)
        out["heading_deg"] = heading.heading_deg
        out["moved_enu"] = moved
        out["hold_drift_m"] = float(np.linalg.norm(held[-1] - held[0]))
        # Leave POSCTL before the sticks stop: silent sticks in POSCTL are a failsafe.
        await act.hold()
        stop.set()
        await streamer

        lat, lon, alt = lla(ORBIT_CENTER_ENU)
        await act.do_orbit(ORBIT_RADIUS_M, ORBIT_SPEED_M_S, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER,
                           lat, lon, alt)
        out["orbit_mode"] = await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.POSCTL, 5,
                                        "orbit (MAVSDK shows POSCTL)")
        c = np.array(ORBIT_CENTER_ENU)

        def on_circle(pv: Any) -> bool:
            p = enu(pv)
            return abs(math.dist(p[:2], c[:2]) - ORBIT_RADIUS_M) < 0.1 and abs(p[2] - c[2]) < 0.1

        def circling(pv: Any) -> bool:
            speed = math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s)
            return on_circle(pv) and speed > 0.9 * ORBIT_SPEED_M_S

        await first(tel.subscribe_position_velocity_ned(), circling, 15, "circling at speed")
        await settle(tel, 2.0)  # the ramp's transient gone
        gen = tel.subscribe_position_velocity_ned()
        radius, speed = [], []
        end = time.monotonic() + 4.5
        async for pv in gen:
            p = enu(pv)
            radius.append(math.dist(p[:2], c[:2]))
            speed.append(math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s))
            if time.monotonic() >= end:
                break
        await gen.aclose()
        out["radius"], out["speed"] = np.array(radius), np.array(speed)
    return out


async def follow_me(port: int) -> dict[str, Any]:
    """Vehicle 2: Follow-Me refused on the ground, without a target, then of the scenario's target."""
    out: dict[str, Any] = {}
    path = TargetPath(SCN.target)
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        system, tel, act = await mavsdk_system(sdk, port)
        fm = FollowMeAsync(system)
        out["config_default"] = await fm.get_config()
        constant = Config.FollowAltitudeMode.CONSTANT
        await fm.set_config(Config(8.0, FOLLOW_DISTANCE_M, 0.1, constant, 5.0, 180.0))
        try:
            await fm.start()
            out["on_ground"] = "accepted"
        except FollowMeError as exc:
            out["on_ground"] = exc.result.name
        await take_off(tel, act)
        texts = tel.subscribe_status_text()
        await fm.start()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.FOLLOW_ME, 5, "FOLLOW_ME")
        said = await first(texts, lambda s: "no target" in s.text, 5, "the no-target notice")
        out["no_target_text"] = said.text
        still = await settle(tel, 1.0)
        out["no_target_drift_m"] = float(np.linalg.norm(still[-1] - still[0]))

        t0 = time.monotonic()
        stop = asyncio.Event()

        async def feed() -> None:
            while not stop.is_set():
                p, v = path.state(time.monotonic() - t0)
                lat, lon, alt = lla((float(p[0]), float(p[1]), float(p[2])))
                vn = enu_to_ned(v)
                await fm.set_target_location(TargetLocation(lat, lon, alt, float(vn[0]), float(vn[1]),
                                                            float(vn[2])))
                await asyncio.sleep(0.1)

        feeder = asyncio.create_task(feed())
        gen = tel.subscribe_position_velocity_ned()
        dist = []
        async for pv in gen:
            t = time.monotonic() - t0
            if t >= FOLLOW_SETTLE_S:
                p = enu(pv)
                tp, _ = path.state(t)
                dist.append(math.hypot(p[0] - tp[0], p[1] - tp[1]))
            if t >= FOLLOW_SETTLE_S + FOLLOW_MEASURE_S:
                break
        await gen.aclose()
        out["altitude_m"] = float(enu(await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5,
                                                   "position"))[2])
        out["still_following"] = await fm.is_active()
        stop.set()
        await feeder
        out["dist"] = np.array(dist)
    return out


@pytest.mark.timeout(120)
def test_mavsdk_posctl_orbit_and_follow_me(sitl: SitlProcess) -> None:
    async def main() -> list[dict[str, Any]]:
        return list(await asyncio.gather(manual_and_orbit(sitl.port(0)), follow_me(sitl.port(1))))

    man, fol = asyncio.run(main())
    assert "Contact:" not in sitl.stderr()  # clear of the boxes and inside the fence throughout

    assert man["posctl_without_sticks"] == "COMMAND_DENIED"
    heading_enu = math.radians(90.0 - man["heading_deg"])
    moved = man["moved_enu"]
    off = math.degrees(abs(math.remainder(math.atan2(moved[1], moved[0]) - heading_enu, 2 * math.pi)))
    print(f"POSCTL: half forward stick for 1.5 s moved {np.linalg.norm(moved[:2]):.2f} m, {off:.1f} deg off "
          f"the heading; centred, drift {man['hold_drift_m']:.3f} m in 1 s")
    assert np.linalg.norm(moved[:2]) > 1.0 and off < 10.0 and abs(moved[2]) < 0.2
    assert man["hold_drift_m"] < 0.1

    r, v = man["radius"], man["speed"]
    print(f"orbit r={ORBIT_RADIUS_M:g} m v={ORBIT_SPEED_M_S:g} m/s over {len(r)} samples: radius error mean "
          f"{np.abs(r - ORBIT_RADIUS_M).mean():.3f} m, max {np.abs(r - ORBIT_RADIUS_M).max():.3f} m; "
          f"speed mean {v.mean():.3f} m/s")
    assert np.abs(r - ORBIT_RADIUS_M).max() < 0.1
    assert v.mean() == pytest.approx(ORBIT_SPEED_M_S, rel=0.05)

    cfg = fol["config_default"]
    assert (cfg.follow_distance_m, cfg.follow_height_m, cfg.follow_angle_deg) == (8.0, 8.0, 180.0)
    assert fol["on_ground"] == "COMMAND_DENIED"
    assert "Follow target: no target, holding" in fol["no_target_text"]
    assert fol["no_target_drift_m"] < 0.1
    d = fol["dist"]
    print(f"Follow-Me of the scenario target at FLW_TGT_DST {FOLLOW_DISTANCE_M:g} m over {len(d)} samples "
          f"({FOLLOW_MEASURE_S:g} s): distance kept mean {d.mean():.3f} m, max {d.max():.3f} m, "
          f"min {d.min():.3f} m")
    assert abs(d.mean() - FOLLOW_DISTANCE_M) < 0.25
    assert np.abs(d - FOLLOW_DISTANCE_M).max() < 0.6
    assert fol["altitude_m"] == pytest.approx(8.0, abs=0.2) and fol["still_following"]


# --------------------------------------------------------------------------- pymavlink: COMMAND_INT


def command_int(c: Any, cmd: int, frame: int, params: tuple[float, ...], x: int, y: int, z: float) -> int:
    """Send COMMAND_INT to vehicle 3 (unused params NaN); the ACK's result (-1: no ACK)."""
    p = [float(v) for v in params] + [math.nan] * (4 - len(params))
    c.mav.command_int_send(3, 1, frame, cmd, 0, 0, *p, x, y, z)
    ack = recv_until(c, "COMMAND_ACK", lambda m: m.command == cmd, timeout=2.0)
    return -1 if ack is None else int(ack.result)


def command_long(c: Any, cmd: int, params: tuple[float, ...]) -> int:
    p = [float(v) for v in params] + [math.nan] * (7 - len(params))
    c.mav.command_long_send(3, 1, cmd, 0, *p)
    ack = recv_until(c, "COMMAND_ACK", lambda m: m.command == cmd, timeout=2.0)
    return -1 if ack is None else int(ack.result)


def e7(deg: float) -> int:
    return round(deg * 1e7)


@pytest.fixture
def vehicle3(sitl: SitlProcess) -> Iterator[Any]:
    """pymavlink on vehicle 3's offboard link (MAVSDK has the links of vehicles 1 and 2)."""
    c = connect(f"udpin:127.0.0.1:{sitl.port(2)}")
    try:
        assert heartbeat_of(c, 3, timeout=15) is not None
        yield c
    finally:
        c.close()


@pytest.mark.timeout(60)
def test_command_int_round_trips_and_refusals(vehicle3: Any) -> None:
    c = vehicle3
    ACC, DENIED = MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_DENIED
    REL, LOCAL = MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_LOCAL_NED
    unset = 0x7FFFFFFF
    custom = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    # POSCTL needs MANUAL_CONTROL; garbage sticks are no sticks.
    assert command_long(c, MAV.MAV_CMD_DO_SET_MODE, (custom, 3, 0)) == DENIED
    assert statustexts(c, "Mode POSCTL denied: no RC", 2.0) is not None
    c.mav.manual_control_send(3, 30000, 0, 500, 0, 0)
    assert statustexts(c, "Manual control refused", 2.0) is not None
    assert command_long(c, MAV.MAV_CMD_DO_SET_MODE, (custom, 2, 0)) == DENIED
    # A garbage target is refused; Follow-Me on the ground is not flying.
    c.mav.follow_target_send(0, 1, 950_000_000, 0, 500.0, [0.0] * 3, [0.0] * 3, [1.0, 0, 0, 0], [0.0] * 3,
                             [0.0] * 3, 0)
    assert statustexts(c, "Follow target refused", 2.0) is not None
    assert command_long(c, MAV.MAV_CMD_DO_SET_MODE, (custom, 4, 8)) == MAV.MAV_RESULT_TEMPORARILY_REJECTED

    # Arm and take off by COMMAND_INT: altitude relative to home, position unset.
    assert command_int(c, MAV.MAV_CMD_COMPONENT_ARM_DISARM, LOCAL, (1.0,), 0, 0, 0.0) == ACC
    assert command_int(c, MAV.MAV_CMD_NAV_TAKEOFF, LOCAL, (), unset, unset, 3.0) == DENIED
    assert command_int(c, MAV.MAV_CMD_NAV_TAKEOFF, REL, (), unset, unset, 3.0) == ACC
    assert heartbeat_of(c, 3, lambda h: h.mode == "AUTO.LOITER", timeout=10) is not None

    alt = SCN.origin.alt_m + 3.0
    orbit = MAV.MAV_CMD_DO_ORBIT
    # An orbit leaving the geofence, and PX4's check of a NaN sent as an integer.
    assert command_int(c, orbit, REL, (20.0, 1.0, 0.0), unset, unset, alt) == DENIED
    assert statustexts(c, "circle of 20 m outside geofence", 2.0) is not None
    assert command_int(c, orbit, REL, (1.5,), 0x7FF80000, 0x7FF80000, alt) == DENIED
    # The orbit of where the vehicle is, its altitude AMSL in GLOBAL_RELATIVE_ALT, as MAVSDK sends it.
    assert command_int(c, orbit, REL, (1.5, 1.0, 0.0), unset, unset, alt) == ACC
    hb = heartbeat_of(c, 3, lambda h: (h.main_mode, h.sub_mode) == (3, 1), timeout=3)
    assert hb is not None and hb.mode == "POSCTL.ORBIT"
    st = recv_until(c, "ORBIT_EXECUTION_STATUS", timeout=2)
    lat, lon, _ = lla(tuple(SCN.spawns[2]))
    assert st is not None and st.radius == pytest.approx(1.5) and st.z == pytest.approx(alt)
    assert abs(st.x - e7(lat)) < 50 and abs(st.y - e7(lon)) < 50  # about where it took off (< 0.5 m)

    # Home moved by COMMAND_INT: the ACK, then the new HOME_POSITION.
    new_lat, new_lon, new_alt = lla((1.0, -2.0, 0.0))
    x, y = e7(new_lat), e7(new_lon)
    assert command_int(c, MAV.MAV_CMD_DO_SET_HOME, MAV.MAV_FRAME_GLOBAL, (0.0,), x, y, new_alt) == ACC
    home = recv_until(c, "HOME_POSITION", lambda m: m.latitude == x, timeout=3)
    assert home is not None and home.longitude == y
    assert command_int(c, MAV.MAV_CMD_DO_REPOSITION, LOCAL, (-1.0,), x, y, 3.0) == DENIED
    assert command_int(c, MAV.MAV_CMD_NAV_LAND, REL, (), unset, unset, 0.0) == ACC
