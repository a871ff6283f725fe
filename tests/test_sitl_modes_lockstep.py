"""Orbit, Follow-Me, POSCTL/ALTCTL, DO_SET_HOME and COMMAND_INT of the SITL autopilot, without sockets.

The pure geometry first (``sanitize_orbit``, ``orbit_reference``, ``orbit_yaw``, the stick
shaping, the target estimate and the follow geometry), then the ``Autopilot`` flying a
``LockstepSim`` vehicle at the node's 100 Hz: each mode flown and measured, every refusal
with its MAV_RESULT and STATUSTEXT, and a fuzz of the new messages. The same flows over
real MAVLink with MAVSDK are in tests/test_sitl_modes.py; the contract is docs/architecture.md,
MAVLink contract (orbit, Follow-Me, manual control, commands).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.frames import enu_to_ned
from protocol.mavlink import decode_heartbeat, mavlink, px4_custom_mode, px4_mode_from_name, px4_mode_name
from protocol.world import load_scenario
from sitl_sim.autopilot import Autopilot, AutopilotConfig, VehicleSnapshot
from sitl_sim.autopilot.follow_me import (
    TargetEstimate,
    estimate_step,
    follow_direction,
    follow_goal,
    predict,
    step_angle,
    track_step,
)
from sitl_sim.autopilot.manual import stick_climb_rate, stick_shape, stick_velocity_xy, stick_yaw_rate
from sitl_sim.autopilot.orbit import orbit_reference, orbit_yaw, sanitize_orbit
from sitl_sim.fleet import AutopilotFleet
from sitl_sim.lockstep import LockstepSim, SimConfig
from sitl_sim.target import TargetPath

MAV = mavlink
SCN = load_scenario("paper")
GCS = MAV.MAVLink(None, srcSystem=255, srcComponent=190)
ACC, TEMP, DENIED = MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_TEMPORARILY_REJECTED, MAV.MAV_RESULT_DENIED
ORBIT_CENTER = (2.0, 0.0, 3.0)


def lla(x: float, y: float, z: float = 0.0) -> tuple[float, float, float]:
    """Latitude, longitude deg and altitude m AMSL of a fleet-frame point (ENU, m)."""
    return SCN.origin.geodetic((x, y, z))


class Flight:
    """One ``Autopilot`` flying one ``LockstepSim`` vehicle, ticked at 100 Hz as ``SitlNode`` does."""

    def __init__(self, spawn: int = 0) -> None:
        home = SCN.spawns[spawn]
        self.sim = LockstepSim(SimConfig(n_vehicles=1, scenario=SCN, spawns_enu=[home]))
        self.ap = Autopilot(AutopilotConfig.from_scenario(SCN, 1, home))
        self.fleet = AutopilotFleet(self.sim, [self.ap])
        self.out: list[Any] = []
        self.texts: list[str] = []
        self.track: list[tuple[float, np.ndarray, np.ndarray, float]] = []

    @property
    def pos(self) -> np.ndarray:
        return self.sim.pos_enu[0].copy()

    @property
    def vel(self) -> np.ndarray:
        return self.sim.vel_enu[0].copy()

    def snapshot(self) -> VehicleSnapshot:
        s = self.sim
        return VehicleSnapshot(s.pos_enu[0], s.vel_enu[0], s.R_enu_flu[0], s.omega_flu[0], bool(s.landed[0]),
                               s.acc_enu[0])

    def send(self, msg: Any) -> list[Any]:
        msg.pack(GCS)
        return self.ap.handle(msg, self.sim.t)

    def command(self, cmd: int, *params: float) -> int:
        p = [float(x) for x in params] + [math.nan] * (7 - len(params))
        return self.send(MAV.MAVLink_command_long_message(1, 1, cmd, 0, *p))[0].result

    def command_int(self, cmd: int, frame: int, params: tuple[float, ...], x: int, y: int,
                    z: float) -> list[Any]:
        p = [float(c) for c in params] + [math.nan] * (4 - len(params))
        return self.send(MAV.MAVLink_command_int_message(1, 1, frame, cmd, 0, 0, *p, x, y, z))

    def run(self, seconds: float, each: Callable[[Flight], None] | None = None) -> None:
        for _ in range(round(seconds / 0.01)):
            if each is not None:
                each(self)
            (out,) = self.fleet.step(0.01)
            self.out.extend(out.messages)
            self.track.append((self.sim.t, self.pos, self.vel, float(self.sim.yaw_enu[0])))
        self.texts.extend(line.text for line in self.ap.pop_log())

    def take_off(self) -> None:
        assert self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACC
        assert self.command(MAV.MAV_CMD_NAV_TAKEOFF) == ACC
        self.run(6.0)
        assert self.ap.mode_name == "AUTO.LOITER"

    def since(self, t0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Times, positions, velocities and yaws tracked since ``t0``."""
        rows = [r for r in self.track if r[0] >= t0]
        return tuple(np.array([r[k] for r in rows]) for k in range(4))  # type: ignore[return-value]

    def contacts(self) -> list[str]:
        """Kinds of the obstacle, geofence and hard-landing contacts so far."""
        return [c.kind for c in self.sim.pop_contacts()]

    def said(self, text: str) -> bool:
        return any(text in t for t in self.texts)


def sticks(x: int = 0, y: int = 0, z: int = 500, r: int = 0, target: int = 1) -> Callable[[Flight], None]:
    def each(f: Flight) -> None:
        f.send(MAV.MAVLink_manual_control_message(target, x, y, z, r, 0))
    return each


def set_mode(f: Flight, name: str) -> int:
    main, sub = px4_mode_from_name(name)
    return f.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


# --------------------------------------------------------------------------- pure geometry


def test_sanitize_orbit_is_pxs_clamp() -> None:
    assert sanitize_orbit(0.2, 1.0, 1000.0) == (1.0, 1.0)
    assert sanitize_orbit(1e6, 1.0, 1000.0) == (1000.0, 1.0)
    assert sanitize_orbit(50.0, 20.0, 1000.0) == (50.0, 10.0)
    r, v = sanitize_orbit(3.0, -5.0, 1000.0)
    assert r == 3.0 and v == pytest.approx(-math.sqrt(6.0))  # v²/r below 2 m/s², sign kept
    assert sanitize_orbit(-4.0, 1.0, 1000.0) == (4.0, 1.0)


def test_orbit_reference_and_yaw() -> None:
    p, v, a = orbit_reference((5.0, 1.0), (2.0, 1.0), 2.0, 1.5)
    np.testing.assert_allclose(p, (4.0, 1.0))
    np.testing.assert_allclose(v, (-1.0, 1.5))  # counter-clockwise: north on the east side; 1 m back in
    _, v, _ = orbit_reference((4.0, 1.0), (2.0, 1.0), 2.0, 1.5)
    np.testing.assert_allclose(v, (0.0, 1.5), atol=1e-12)
    np.testing.assert_allclose(a, (-1.125, 0.0))  # v²/r toward the centre
    on_east = ((4.0, 1.0), (2.0, 1.0), 2.0)
    yaw, rate = orbit_yaw(MAV.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TO_CIRCLE_CENTER, *on_east, 1.5, 0.3)
    assert abs(yaw) == pytest.approx(math.pi) and rate == pytest.approx(0.75)
    yaw, _ = orbit_yaw(MAV.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TANGENT_TO_CIRCLE, *on_east, -1.5, 0.3)
    assert yaw == pytest.approx(-math.pi / 2)  # clockwise: south on the east side
    assert orbit_yaw(MAV.ORBIT_YAW_BEHAVIOUR_HOLD_INITIAL_HEADING, *on_east, 1.5, 0.3) == (0.3, 0.0)
    assert math.isnan(orbit_yaw(MAV.ORBIT_YAW_BEHAVIOUR_UNCONTROLLED, *on_east, 1.5, 0.3)[0])
    p, _, _ = orbit_reference((2.0, 1.0), (2.0, 1.0), 2.0, 1.5, fallback_rad=math.pi / 2)
    np.testing.assert_allclose(p, (2.0, 3.0))  # at the centre: along the fallback direction


def test_stick_shaping_as_px4() -> None:
    assert stick_shape(0.05, 0.6, 0.1) == 0.0
    assert stick_shape(1.0, 0.6, 0.1) == pytest.approx(1.0)
    assert stick_shape(-1.5, 0.6, 0.1) == pytest.approx(-1.0)
    assert stick_shape(0.55, 0.0, 0.1) == pytest.approx(0.5)
    assert stick_shape(0.5, 1.0, 0.0) == pytest.approx(0.125)
    north = stick_velocity_xy(1.0, 0.0, math.pi / 2, 10.0, 0.0, 0.0)  # forward, heading north
    np.testing.assert_allclose(north, (0.0, 10.0), atol=1e-12)
    np.testing.assert_allclose(stick_velocity_xy(0.0, 1.0, 0.0, 10.0, 0.0, 0.0), (0.0, -10.0), atol=1e-12)
    assert np.hypot(*stick_velocity_xy(1.0, 1.0, 0.3, 10.0, 0.0, 0.0)) == pytest.approx(10.0)
    assert stick_climb_rate(1.0, 3.0, 1.5, 0.0, 0.0) == 3.0
    assert stick_climb_rate(-1.0, 3.0, 1.5, 0.0, 0.0) == -1.5
    assert stick_yaw_rate(1.0, 150.0, 0.0, 0.0) == pytest.approx(-math.radians(150.0))


def test_follow_geometry_and_target_estimate() -> None:
    assert abs(follow_direction(0.0, 180.0)) == pytest.approx(math.pi)  # behind a target heading east
    assert follow_direction(0.0, 90.0) == pytest.approx(-math.pi / 2)  # its right: south
    a, rate = step_angle(3.0, -3.0, 1.0, 0.1)
    assert a == pytest.approx(3.1) and rate == pytest.approx(1.0)  # the short way, across ±π
    p, v, a = follow_goal((1.0, 2.0, 0.0), (1.0, 0.0, 0.0), math.pi, 0.5, 3.0, 8.0)
    np.testing.assert_allclose(p, (-2.0, 2.0, 8.0), atol=1e-12)
    np.testing.assert_allclose(v, (1.0, -1.5, 0.0), atol=1e-12)
    np.testing.assert_allclose(a, (0.75, 0.5, 0.0), atol=1e-12)  # the target's turn, the goal's about it
    est: TargetEstimate | None = None
    for k in range(100):
        t = 0.1 * k
        est = estimate_step(est, (1.0 + 0.8 * t, -0.5 * t, 0.0), None, t, 0.1)
    assert est is not None
    np.testing.assert_allclose(est.vel, (0.8, -0.5, 0.0), atol=1e-3)
    np.testing.assert_allclose(predict(est, 10.9), (1.0 + 0.8 * 10.9, -0.5 * 10.9, 0.0), atol=1e-2)
    est = estimate_step(est, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 9.8, 0.1)  # older than the estimate
    assert est.t == pytest.approx(9.9)
    p, v, a = track_step(np.zeros(3), np.zeros(3), (100.0, 0.0, 100.0), np.zeros(3), np.zeros(3), 0.1,
                         (3.0, 4.0, 3.0), (12.0, 3.0, 1.5))
    np.testing.assert_allclose(a, (3.0, 0.0, 4.0))


def test_px4_orbit_mode_on_the_wire() -> None:
    assert px4_mode_name(3, 1) == "POSCTL.ORBIT" and px4_mode_from_name("orbit") == (3, 1)
    assert px4_custom_mode(3, 1) == 16973824  # PX4's NAVIGATION_STATE_ORBIT custom_mode
    assert px4_mode_name(3, 7) == "POSCTL"


# --------------------------------------------------------------------------- orbit flown


def orbit_flight(radius: float, speed: float, behaviour: int = 0, seconds: float = 16.0) -> Flight:
    f = Flight()
    f.take_off()
    assert f.command(MAV.MAV_CMD_DO_ORBIT, radius, speed, behaviour, math.nan, *lla(*ORBIT_CENTER)) == ACC
    f.run(seconds)
    return f


@pytest.mark.parametrize(("radius", "speed"), [(2.5, 1.5), (-2.5, 1.8)])  # v/r below MPC_YAWRAUTO_MAX
def test_orbit_is_flown_at_radius_and_speed(radius: float, speed: float) -> None:
    f = orbit_flight(radius, speed)
    assert f.ap.mode_name == "POSCTL.ORBIT"
    _, p, v, yaw = f.since(f.sim.t - 8.0)
    c = np.array(ORBIT_CENTER)
    d = np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
    sp = np.hypot(v[:, 0], v[:, 1])
    print(f"orbit r={radius:g} v={speed:g}: radius error mean {np.abs(d - abs(radius)).mean():.3f} m, "
          f"max {np.abs(d - abs(radius)).max():.3f} m; speed mean {sp.mean():.3f} m/s; "
          f"altitude error max {np.abs(p[:, 2] - c[2]).max():.3f} m")
    assert np.abs(d - abs(radius)).max() < 0.05
    assert sp.mean() == pytest.approx(speed, rel=0.03)
    assert np.abs(p[:, 2] - c[2]).max() < 0.03
    turned = np.unwrap(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))
    assert (turned[-1] - turned[0] < 0) == (radius > 0)  # positive radius: clockwise, seen from above
    to_c = np.arctan2(c[1] - p[:, 1], c[0] - p[:, 0])
    assert np.abs(np.angle(np.exp(1j * (yaw - to_c)))).max() < math.radians(5)  # front to the centre
    status = [m for m in f.out if m.get_type() == "ORBIT_EXECUTION_STATUS"]
    assert len(status) == pytest.approx(2 * 16, abs=2)
    lat, lon, alt = lla(*ORBIT_CENTER)
    last = status[-1]
    assert last.radius == pytest.approx(radius) and last.frame == MAV.MAV_FRAME_GLOBAL
    assert (last.x, last.y) == (round(lat * 1e7), round(lon * 1e7)) and last.z == pytest.approx(alt)
    hb = [decode_heartbeat(m) for m in f.out if m.get_type() == "HEARTBEAT"][-1]
    assert (hb.main_mode, hb.sub_mode) == (3, 1) and f.contacts() == []


@pytest.mark.parametrize("behaviour", [1, 3])
def test_orbit_yaw_behaviours(behaviour: int) -> None:
    f = Flight()
    f.take_off()
    yaw0 = float(f.sim.yaw_enu[0])
    assert f.command(MAV.MAV_CMD_DO_ORBIT, 2.5, 1.5, behaviour, math.nan, *lla(*ORBIT_CENTER)) == ACC
    f.run(12.0)
    _, _, v, yaw = f.since(f.sim.t - 4.0)
    want = np.full(len(yaw), yaw0) if behaviour == 1 else np.arctan2(v[:, 1], v[:, 0])
    assert np.abs(np.angle(np.exp(1j * (yaw - want)))).max() < math.radians(6)


def refused(f: Flight, cmd: int, *params: float) -> tuple[int, str]:
    """The result of a command and the STATUSTEXT it brought (one notice per cause a second: wait it out)."""
    f.texts.clear()
    result = f.command(cmd, *params)
    f.run(1.05)
    return result, " | ".join(f.texts)


def test_orbit_refusals_and_clamps() -> None:
    f = Flight()
    assert refused(f, MAV.MAV_CMD_DO_ORBIT, 2.0, 1.0) == (TEMP, "Orbit denied: not flying")
    f.take_off()
    c = lla(*ORBIT_CENTER)
    cases = [
        ((20.0, 1.0, 0, math.nan, *c), "Orbit denied: circle of 20 m outside geofence"),
        ((1e6, 1.0, 0, math.nan, *c), "circle of 1000 m outside geofence"),  # clamped to MC_ORBIT_RAD_MAX
        ((math.inf, 1.0, 0, math.nan, *c), "not finite"),
        ((2.0, -math.inf, 0, math.nan, *c), "not finite"),
        ((2.0, 1.0, 7, math.nan, *c), "Orbit denied: yaw behaviour 7 not in 0..4"),
        ((2.0, 1.0, 1.5, math.nan, *c), "yaw behaviour 1.5 not in 0..4"),
        ((2.0, 1.0, 0, math.nan, 95.0, c[1], c[2]), "off the globe"),
        ((2.0, 1.0, 0, math.nan, c[0], c[1], math.inf), "altitude not finite"),
    ]
    for params, text in cases:
        result, said = refused(f, MAV.MAV_CMD_DO_ORBIT, *params)
        assert result == DENIED and text in said, (params, said)
    assert f.ap.mode_name == "AUTO.LOITER"
    # MAVSDK's do_orbit with a NaN centre sends x = y = INT32_MIN: a latitude off the globe.
    r = f.command_int(MAV.MAV_CMD_DO_ORBIT, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, (2.0, 1.0, 0.0),
                      -(2**31), -(2**31), math.nan)
    assert r[0].result == DENIED
    result, said = refused(f, MAV.MAV_CMD_DO_ORBIT, 0.2, 5.0, 0, math.nan, *c)
    assert result == ACC and "limited to 1 m, 1.41421 m/s" in said
    f.run(8.0)
    status = [m for m in f.out if m.get_type() == "ORBIT_EXECUTION_STATUS"][-1]
    assert status.radius == pytest.approx(1.0)  # clamped to PX4's smallest radius, 1 m
    _, p, v, _ = f.since(f.sim.t - 2.0)
    d = np.hypot(p[:, 0] - ORBIT_CENTER[0], p[:, 1] - ORBIT_CENTER[1])
    assert np.abs(d - 1.0).max() < 0.12
    # At PX4's 2 m/s² the attitude lags the turning thrust: the angular rate is kept, v / r.
    assert (np.hypot(v[:, 0], v[:, 1]) / d).mean() == pytest.approx(math.sqrt(2.0), rel=0.06)


def test_orbit_nan_centre_and_set_mode_orbit_the_current_position() -> None:
    f = Flight()
    f.take_off()
    here = f.pos
    assert f.command(MAV.MAV_CMD_DO_ORBIT, 1.5, 1.0) == ACC
    f.run(10.0)
    _, p, _, _ = f.since(f.sim.t - 3.0)
    assert np.abs(np.hypot(p[:, 0] - here[0], p[:, 1] - here[1]) - 1.5).max() < 0.05
    assert f.command(MAV.MAV_CMD_DO_ORBIT, math.nan, 0.5) == ACC  # radius kept, speed changed
    f.run(6.0)
    _, p, v, _ = f.since(f.sim.t - 2.0)
    assert np.abs(np.hypot(p[:, 0] - here[0], p[:, 1] - here[1]) - 1.5).max() < 0.05
    assert np.hypot(v[:, 0], v[:, 1]).mean() == pytest.approx(0.5, rel=0.05)
    assert set_mode(f, "AUTO.LOITER") == ACC
    f.run(2.0)
    here = f.pos
    assert set_mode(f, "ORBIT") == ACC
    f.run(8.0)
    assert f.ap.mode_name == "POSCTL.ORBIT"
    _, p, v, _ = f.since(f.sim.t - 2.0)
    assert np.abs(np.hypot(p[:, 0] - here[0], p[:, 1] - here[1]) - 1.0).max() < 0.08  # PX4's 1 m, 1 m/s
    assert np.hypot(v[:, 0], v[:, 1]).mean() == pytest.approx(1.0, rel=0.08)


# --------------------------------------------------------------------------- Follow-Me flown


def feed_target(path: TargetPath, t0: float, hz: float = 10.0) -> Callable[[Flight], None]:
    """FOLLOW_TARGET from the scenario's target model at ``hz``, as a field GCS would send its tracker's."""
    due = [t0]

    def each(f: Flight) -> None:
        t = f.sim.t
        if t < due[0]:
            return
        due[0] += 1.0 / hz
        p, v = path.state(t - t0)
        lat, lon, alt = lla(*p)
        vn = [float(c) for c in enu_to_ned(v)]
        f.send(MAV.MAVLink_follow_target_message(0, 1, round(lat * 1e7), round(lon * 1e7), alt, vn,
                                                 [math.nan] * 3, [1.0, math.nan, math.nan, math.nan],
                                                 [math.nan] * 3, [math.nan] * 3, 0))
    return each


@pytest.mark.parametrize(("angle", "distance"), [(180.0, 3.0), (-90.0, 2.0)])
def test_follow_me_keeps_distance_and_angle_to_the_scenario_target(angle: float, distance: float) -> None:
    path = TargetPath(SCN.target)
    f = Flight(spawn=1)
    f.take_off()
    f.ap.params.set("FLW_TGT_DST", distance)
    f.ap.params.set("FLW_TGT_FA", angle)
    assert set_mode(f, "AUTO.FOLLOW_TARGET") == ACC
    t0 = f.sim.t
    f.run(26.0, feed_target(path, t0))
    t, p, _, yaw = f.since(t0 + 8.0)
    tp = np.array([path.state(ti - t0)[0] for ti in t])
    tv = np.array([path.state(ti - t0)[1] for ti in t])
    d = np.hypot(p[:, 0] - tp[:, 0], p[:, 1] - tp[:, 1])
    bearing = np.arctan2(p[:, 1] - tp[:, 1], p[:, 0] - tp[:, 0])
    want = np.arctan2(tv[:, 1], tv[:, 0]) - math.radians(angle)
    off = np.abs(np.angle(np.exp(1j * (bearing - want))))
    print(f"follow FA {angle:g} DST {distance:g}: distance kept mean {d.mean():.3f} m, max error "
          f"{np.abs(d - distance).max():.3f} m; angle error mean {math.degrees(off.mean()):.1f} deg")
    assert abs(d.mean() - distance) < 0.15
    assert np.abs(d - distance).max() < 0.4
    assert math.degrees(off.mean()) < 15.0
    assert np.abs(p[:, 2] - 8.0).max() < 0.1  # FLW_TGT_HT above home
    to_t = np.arctan2(tp[:, 1] - p[:, 1], tp[:, 0] - p[:, 0])
    assert np.abs(np.angle(np.exp(1j * (yaw - to_t)))).mean() < math.radians(10)  # facing the target
    assert min(float(SCN.obstacle_distance(q)) for q in p) > 0.5 and f.contacts() == []
    assert f.ap.mode_name == "AUTO.FOLLOW_TARGET" and not f.said("no target")


def test_follow_me_without_a_target_holds_and_says_so() -> None:
    f = Flight(spawn=1)
    assert set_mode(f, "AUTO.FOLLOW_TARGET") == TEMP  # on the ground
    f.take_off()
    # Garbage target positions are refused and do not make a target.
    bad = MAV.MAVLink_follow_target_message(0, 1, 950_000_000, 85_000_000, 500.0, [0.0] * 3, [0.0] * 3,
                                            [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3, 0)
    assert f.send(bad) == []
    nan_alt = MAV.MAVLink_follow_target_message(0, 1, 473_977_420, 85_455_940, math.nan, [0.0] * 3, [0.0] * 3,
                                                [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3, 0)
    f.send(nan_alt)
    assert f.ap.target is None
    here = f.pos
    assert set_mode(f, "AUTO.FOLLOW_TARGET") == ACC
    f.run(3.0)
    assert f.ap.mode_name == "AUTO.FOLLOW_TARGET"
    assert np.linalg.norm(f.pos - here) < 0.05
    assert f.said("Follow target: no target, holding") and f.said("Follow target refused")
    # A target that goes silent is lost after 2.5 s: the vehicle brakes and holds.
    path = TargetPath(SCN.target)
    feed = feed_target(path, f.sim.t)
    f.run(4.0, feed)
    f.texts.clear()
    f.run(5.0)
    stopped = f.pos
    f.run(2.0)
    assert np.linalg.norm(f.pos - stopped) < 0.05 and f.said("no target")


# --------------------------------------------------------------------------- POSCTL and ALTCTL flown


def test_posctl_needs_sticks_and_flies_them() -> None:
    f = Flight()
    f.take_off()
    assert set_mode(f, "POSCTL") == DENIED and set_mode(f, "ALTCTL") == DENIED
    f.run(0.1)
    assert f.said("Mode POSCTL denied: no RC")
    f.ap.params.set("COM_RC_IN_MODE", 4)  # stick input disabled: MANUAL_CONTROL is no RC
    f.run(0.2, sticks())
    assert set_mode(f, "POSCTL") == DENIED
    f.ap.params.set("COM_RC_IN_MODE", 3)
    f.run(0.2, sticks(x=5000))  # garbage: refused, not counted as sticks
    assert set_mode(f, "POSCTL") == DENIED and f.said("Manual control refused: x 5000")
    f.run(0.2, sticks(target=7))  # for another vehicle
    assert set_mode(f, "POSCTL") == DENIED
    f.run(0.2, sticks())
    assert set_mode(f, "POSCTL") == ACC and f.ap.mode_name == "POSCTL"
    hb = [m for m in f.out if m.get_type() == "HEARTBEAT"]
    f.run(1.1, sticks())
    hb = [m for m in f.out if m.get_type() == "HEARTBEAT"][-1]
    assert hb.base_mode & MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED and decode_heartbeat(hb).mode == "POSCTL"
    start = f.pos
    f.run(2.5, sticks(x=500))  # half forward stick, heading east (yaw 0)
    moved = f.pos - start
    want = stick_velocity_xy(0.5, 0.0, 0.0, 10.0, 0.6, 0.1)
    assert moved[0] > 3.0 and abs(moved[1]) < 0.05 and abs(moved[2]) < 0.1
    assert f.vel[0] == pytest.approx(want[0], rel=0.05)
    f.run(2.0, sticks())  # centred: brake and hold
    held = f.pos
    f.run(1.0, sticks())
    assert np.linalg.norm(f.pos - held) < 0.1 and np.linalg.norm(f.vel) < 0.1
    yaw0 = float(f.sim.yaw_enu[0])
    f.run(1.5, sticks(z=900, r=1000, y=0x7FFF))  # climb and yaw clockwise; roll axis unused
    assert f.pos[2] - held[2] > 1.0  # near the ground the climb is MPC_TKO_SPEED
    assert math.remainder(float(f.sim.yaw_enu[0]) - yaw0, 2 * math.pi) < -math.radians(100)
    assert np.hypot(*(f.pos - held)[:2]) < 0.15


def test_altctl_coasts_and_sticks_never_leave_the_fence() -> None:
    f = Flight()
    f.take_off()
    f.run(0.2, sticks())
    assert set_mode(f, "ALTCTL") == ACC
    f.run(1.0, sticks(x=400))
    v = f.vel
    f.run(1.0, sticks())
    assert np.linalg.norm(f.vel[:2] - v[:2]) < 0.15 and f.vel[0] > 0.3  # no position hold: it coasts
    assert set_mode(f, "POSCTL") == ACC
    f.run(12.0, sticks(x=1000))  # full stick east, toward the fence at x = 15 m
    assert f.pos[0] < SCN.workspace.max[0] and np.linalg.norm(f.vel) < 0.1
    assert f.ap.mode_name == "POSCTL" and f.contacts() == []


def test_posctl_from_the_ground_takes_off_and_lands_with_the_throttle() -> None:
    f = Flight()
    f.run(0.2, sticks(z=0))
    assert set_mode(f, "POSCTL") == ACC
    assert f.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACC
    f.run(1.0, sticks(z=0, x=800))  # throttle down, stick forward: stays where it stands
    assert np.linalg.norm(f.pos[:2] - SCN.spawns[0][:2]) < 0.02
    f.run(2.0, sticks(z=1000))
    assert f.pos[2] > 2.0
    f.run(6.0, sticks(z=0))  # down at MPC_LAND_SPEED near the ground: a soft touch-down
    assert f.pos[2] < 0.02
    f.run(3.0, sticks(z=0))
    assert not f.ap.armed  # auto-disarm after landing
    assert f.contacts() == []


@pytest.mark.parametrize(("action", "then"), [(2, "AUTO.RTL"), (3, "AUTO.LAND"), (1, "AUTO.LOITER")])
def test_manual_control_loss_fails_safe(action: int, then: str) -> None:
    f = Flight()
    f.take_off()
    f.ap.params.set("NAV_RCL_ACT", action)
    f.run(0.2, sticks())
    assert set_mode(f, "POSCTL") == ACC
    f.run(1.0, sticks())
    f.run(0.6)
    assert f.ap.mode_name == "AUTO.LOITER" and f.ap.failsafe_active
    assert f.said("Failsafe: manual control lost, Hold")
    f.run(5.0)
    assert then in [name for _, name, _ in f.ap.mode_log][-2:]  # (RTL from above home lands at once)


def test_manual_control_back_before_the_action_returns_to_posctl() -> None:
    f = Flight()
    f.take_off()
    f.run(0.2, sticks())
    assert set_mode(f, "POSCTL") == ACC
    f.run(1.0)
    assert f.ap.mode_name == "AUTO.LOITER"
    f.run(0.5, sticks())
    assert f.ap.mode_name == "POSCTL" and not f.ap.failsafe_active and f.said("Manual control regained")
    f.ap.params.set("NAV_RCL_ACT", 0)  # disabled: the sticks count as centred, the vehicle holds
    f.run(2.0)
    assert f.ap.mode_name == "POSCTL" and np.linalg.norm(f.vel) < 0.1


# --------------------------------------------------------------------------- COMMAND_INT and DO_SET_HOME


def e7(deg: float) -> int:
    return round(deg * 1e7)


def test_command_int_takes_what_command_long_takes() -> None:
    f = Flight()
    REL, GLOBAL_INT = MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_GLOBAL_INT
    LOCAL = MAV.MAV_FRAME_LOCAL_NED
    unset = 0x7FFFFFFF
    assert f.command_int(MAV.MAV_CMD_COMPONENT_ARM_DISARM, LOCAL, (1.0,), 0, 0, 0.0)[0].result == ACC
    r = f.command_int(MAV.MAV_CMD_NAV_TAKEOFF, LOCAL, (), unset, unset, 3.0)
    assert r[0].result == DENIED  # a positional command needs a global frame
    assert f.command_int(MAV.MAV_CMD_NAV_TAKEOFF, REL, (), unset, unset, 3.0)[0].result == ACC
    f.run(6.0)
    assert f.pos[2] == pytest.approx(3.0, abs=0.1)
    goal = lla(4.0, 1.0, 3.5)
    r = f.command_int(MAV.MAV_CMD_DO_REPOSITION, GLOBAL_INT, (-1.0, 1.0), e7(goal[0]), e7(goal[1]), goal[2])
    assert r[0].result == ACC
    f.run(5.0)
    np.testing.assert_allclose(f.pos, (4.0, 1.0, 3.5), atol=0.05)
    # DO_ORBIT's z is AMSL even in GLOBAL_RELATIVE_ALT, as PX4 reads it and MAVSDK sends it.
    c = lla(*ORBIT_CENTER)
    r = f.command_int(MAV.MAV_CMD_DO_ORBIT, REL, (2.0, 1.0, 0.0), e7(c[0]), e7(c[1]), c[2])
    assert r[0].result == ACC
    f.run(0.6)
    st = [m for m in f.out if m.get_type() == "ORBIT_EXECUTION_STATUS"][-1]
    assert st.z == pytest.approx(c[2]) and (st.x, st.y) == (e7(c[0]), e7(c[1]))
    # PX4's check: x and y both 0x7FF80000 is a NaN sent as an integer.
    assert f.command_int(MAV.MAV_CMD_DO_ORBIT, REL, (2.0,), 0x7FF80000, 0x7FF80000, c[2])[0].result == DENIED
    # Commands without a position take any frame.
    r = f.command_int(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, LOCAL, (MAV.MAVLINK_MSG_ID_GPS_RAW_INT, 500_000.0),
                      0, 0, 0.0)
    assert r[0].result == ACC
    r = f.command_int(MAV.MAV_CMD_REQUEST_MESSAGE, LOCAL, (MAV.MAVLINK_MSG_ID_HOME_POSITION,), 0, 0, 0.0)
    assert [m.get_type() for m in r] == ["COMMAND_ACK", "HOME_POSITION"] and r[0].result == ACC
    assert f.command_int(31011, GLOBAL_INT, (), 0, 0, 0.0)[0].result == MAV.MAV_RESULT_UNSUPPORTED


def test_set_home_moves_rtl_and_home_position() -> None:
    f = Flight()
    f.take_off()
    new = lla(-2.0, 3.0, 0.0)
    nan = math.nan
    assert f.command(MAV.MAV_CMD_DO_SET_HOME, 0, nan, nan, nan, nan, nan, new[2]) == DENIED
    far = lla(40.0, 0.0, 0.0)
    assert f.command(MAV.MAV_CMD_DO_SET_HOME, 0, math.nan, math.nan, math.nan, *far) == DENIED
    r = f.command_int(MAV.MAV_CMD_DO_SET_HOME, MAV.MAV_FRAME_GLOBAL, (0.0,), e7(new[0]), e7(new[1]), new[2])
    assert [m.get_type() for m in r] == ["COMMAND_ACK", "HOME_POSITION"] and r[0].result == ACC
    assert (r[1].latitude, r[1].longitude) == (e7(new[0]), e7(new[1]))
    assert f.command(MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACC
    f.run(12.0)
    np.testing.assert_allclose(f.pos[:2], (-2.0, 3.0), atol=0.1)
    assert f.sim.landed[0]
    assert f.command(MAV.MAV_CMD_DO_SET_HOME, 1) == ACC  # here
    assert f.ap._home_lla[0] == pytest.approx(new[0])


# --------------------------------------------------------------------------- fuzz

_F32 = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                 st.sampled_from([0.0, 1.0, -1.0, 2.5, 0.2, 1e6, 3.0, 4.0, 8.0]))
_I16 = st.one_of(st.integers(-(2**15), 2**15 - 1), st.sampled_from([0, 500, 1000, -1000, 0x7FFF]))
_I32 = st.one_of(st.integers(-(2**31), 2**31 - 1), st.sampled_from([0, 0x7FFFFFFF, 0x7FF80000, 473977420]))


def _new_messages() -> st.SearchStrategy[Any]:
    def manual(x: int, y: int, z: int, r: int) -> Any:
        return MAV.MAVLink_manual_control_message(1, x, y, z, r, 0)

    def follow(lat: int, lon: int, alt: float, v: list[float]) -> Any:
        return MAV.MAVLink_follow_target_message(0, 1, lat, lon, alt, v, [0.0] * 3, [1.0, 0, 0, 0], [0.0] * 3,
                                                 [0.0] * 3, 0)

    def cmd(c: int, ps: list[float]) -> Any:
        return MAV.MAVLink_command_long_message(1, 1, c, 0, *ps)

    def cmd_int(c: int, frame: int, x: int, y: int, ps: list[float]) -> Any:
        return MAV.MAVLink_command_int_message(1, 1, frame, c, 0, 0, *ps[:4], x, y, ps[4])

    def mode(main: int, sub: int) -> Any:
        return MAV.MAVLink_command_long_message(1, 1, MAV.MAV_CMD_DO_SET_MODE, 0, 1, main, sub, 0, 0, 0, 0)

    cmds = st.sampled_from([MAV.MAV_CMD_DO_ORBIT, MAV.MAV_CMD_DO_SET_HOME, MAV.MAV_CMD_NAV_TAKEOFF,
                            MAV.MAV_CMD_COMPONENT_ARM_DISARM])
    return st.one_of(
        st.builds(manual, _I16, _I16, _I16, _I16),
        st.builds(follow, _I32, _I32, _F32, st.lists(_F32, min_size=3, max_size=3)),
        st.builds(cmd, cmds, st.lists(_F32, min_size=7, max_size=7)),
        st.builds(cmd_int, cmds, st.sampled_from([0, 1, 3, 5, 6]), _I32, _I32, st.lists(_F32, min_size=5,
                                                                                         max_size=5)),
        st.builds(mode, st.sampled_from([2, 3, 4]), st.sampled_from([0, 1, 3, 8, 200])),
    )


@settings(derandomize=True, max_examples=150, deadline=None)
@given(msgs=st.lists(_new_messages(), min_size=1, max_size=20), z=st.floats(0.0, 9.0),
       speed=st.floats(-20.0, 20.0))
def test_new_messages_never_crash_nor_leave_the_fence(msgs: list[Any], z: float, speed: float) -> None:
    ap = Autopilot(AutopilotConfig.from_scenario(SCN, 1, SCN.spawns[0]))
    packer = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
    state = VehicleSnapshot(np.array([2.5, 2.0, z]), np.array([speed, 0.0, 0.0]), np.eye(3), np.zeros(3),
                            z < 0.05)
    lo, hi = np.array(SCN.workspace.min), np.array(SCN.workspace.max)
    t = 0.0
    ap.handle(MAV.MAVLink_command_long_message(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0,
                                               0, 0), t)
    for m in msgs:
        m.pack(GCS)
        for reply in ap.handle(m, t):
            reply.pack(packer)
        for _ in range(3):
            t += 0.01
            out = ap.tick(t, state)
            for msg in out.messages:
                msg.pack(packer)
            sp = out.setpoint
            vals = np.array([*sp.pos_enu, *sp.vel_enu, *sp.acc_enu, sp.yaw_enu, sp.yaw_rate_enu])
            assert not np.isinf(vals).any()
            pos = np.array(sp.pos_enu)
            assert (np.isnan(pos) | ((pos >= lo - 1e-9) & (pos <= hi + 1e-9))).all() or not out.armed, pos
