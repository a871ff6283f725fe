"""Offboard in every form PX4 takes: the frames, the masks, attitude and body rates, their refusals.

Three layers, fastest first:

- ``protocol.mavlink.offboard`` alone: SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED (each
  component on its own) and BODY_NED (velocity turned by the yaw, acceleration by the whole
  attitude), the offset frames refused as PX4 refuses them, SET_POSITION_TARGET_GLOBAL_INT in
  its altitude frames, SET_ATTITUDE_TARGET's masks, and every refusal;
- the ``Autopilot`` object, fed pymavlink messages, with a ``LockstepSim`` in the loop
  (``sitl_sim.fleet.AutopilotFleet``, what the node runs): offboard entry and loss for every
  kind, refusals counted and announced once, the geofence on every position form but not on
  an attitude (the uploaded fence's breach failsafe takes over), yaw rate, acceleration-only
  axes, body rates;
- native MAVSDK 4.x against one real ``sitl-sim`` (big world): ``set_velocity_body``,
  ``set_attitude`` and ``set_position_global`` flown one after the other, the tracking errors
  measured from telemetry and printed (``pytest -s``; docs/benchmarks.md, "Offboard forms").

docs/architecture.md, "MAVLink contract" (offboard).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sitl_helpers import SitlProcess, connect_autopilot, first

from protocol.frames import (
    enu_to_ned,
    ned_to_geodetic,
    quat_enu_flu_to_ned_frd,
    quat_to_rotmat,
    rotmat_to_quat,
    yaw_enu_to_ned,
)
from protocol.mavlink import (
    ATTITUDE_TARGET_THRUST_BODY_SET,
    Setpoint,
    SetpointError,
    attitude_target_from_msg,
    mavlink,
    position_target_from_global_int,
    position_target_from_local_ned,
    setpoint_to_msg,
)
from protocol.world import load_scenario
from sitl_sim.autopilot import Autopilot, AutopilotConfig, UploadedFence, VehicleSnapshot
from sitl_sim.fleet import AutopilotFleet
from sitl_sim.lockstep import LockstepSim, SimConfig

M = mavlink
NAN = math.nan
BIG = load_scenario("big")
PAPER = load_scenario("paper")
ORIGIN = (BIG.origin.lat_deg, BIG.origin.lon_deg, BIG.origin.alt_m)

IGN_POS, IGN_VEL, IGN_ACC = 0b111, 0b111 << 3, 0b111 << 6
FORCE, IGN_YAW, IGN_YAW_RATE = 512, 1024, 2048
ATT_IGN_RATES, ATT_IGN_THROTTLE, ATT_IGN_ATTITUDE = 0b111, 64, 128


def rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ry(pitch: float) -> np.ndarray:
    c, s = math.cos(pitch), math.sin(pitch)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def local(frame: int, mask: int, pos: tuple[float, ...] = (0, 0, 0), vel: tuple[float, ...] = (0, 0, 0),
          acc: tuple[float, ...] = (0, 0, 0), yaw: float = 0.0, rate: float = 0.0, sysid: int = 1) -> Any:
    return M.MAVLink_set_position_target_local_ned_message(0, sysid, 1, frame, mask, *pos, *vel, *acc, yaw,
                                                          rate)


def global_int(frame: int, mask: int, lat: float, lon: float, alt: float, vel: tuple[float, ...] = (0, 0, 0),
               acc: tuple[float, ...] = (0, 0, 0), yaw: float = 0.0, rate: float = 0.0) -> Any:
    return M.MAVLink_set_position_target_global_int_message(0, 1, 1, frame, mask, round(lat * 1e7),
                                                            round(lon * 1e7), alt, *vel, *acc, yaw, rate)


def attitude(mask: int, q_ned_frd: tuple[float, ...] = (1, 0, 0, 0), rates_frd: tuple[float, ...] = (0, 0, 0),
             thrust: float = 0.5) -> Any:
    return M.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q_ned_frd), *rates_frd, thrust)


def q_ned_frd(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """The wire quaternion (FRD body to NED) of Euler angles (rad, ZYX), as MAVSDK builds it."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


# --------------------------------------------------------------------------- protocol: LOCAL_NED


def test_local_ned_uses_each_component_the_mask_leaves() -> None:
    # x, y position (NED) with a climb rate: z position and vx, vy ignored, as MAVROS sends "hold
    # the horizontal point, climb at 0.5 m/s"
    mask = 0b100 | 0b011 << 3 | IGN_ACC | IGN_YAW
    t = position_target_from_local_ned(
        local(M.MAV_FRAME_LOCAL_NED, mask, (3.0, -2.0, 9.0), (7.0, 7.0, -0.5), rate=0.25), np.eye(3))
    assert t.pos_enu[:2] == (-2.0, 3.0) and math.isnan(t.pos_enu[2])
    assert math.isnan(t.vel_enu[0]) and math.isnan(t.vel_enu[1]) and t.vel_enu[2] == 0.5
    assert not t.uses_acceleration and math.isnan(t.yaw_enu)
    assert t.yaw_rate_enu == -0.25          # clockwise seen from above on the wire, about up inside
    full = position_target_from_local_ned(local(M.MAV_FRAME_LOCAL_NED, 0, (1, 2, -3), (4, 5, -6), (7, 8, -9),
                                                yaw=0.0), np.eye(3))
    assert (full.pos_enu, full.vel_enu, full.acc_enu) == ((2, 1, 3), (5, 4, 6), (8, 7, 9))
    assert full.yaw_enu == pytest.approx(math.pi / 2)   # north on the wire


coord = st.floats(-1000, 1000, allow_nan=False, width=32)
triple = st.tuples(coord, coord, coord)


angle = st.one_of(st.none(), st.floats(-3.0, 3.0, width=32))


@given(st.one_of(st.none(), triple), st.one_of(st.none(), triple), st.one_of(st.none(), triple), angle, angle)
def test_local_ned_reads_what_the_station_packs(pos: Any, vel: Any, acc: Any, yaw: Any, rate: Any) -> None:
    """The station's setpoints (whole groups, ``setpoint_to_msg``) decode on the vehicle as it meant them."""
    sp = Setpoint(pos_enu=pos, vel_enu=vel, acc_enu=acc, yaw_enu=yaw, yaw_rate_enu=rate)
    msg = setpoint_to_msg(sp, target_system=1)
    if pos is None and vel is None and acc is None:
        with pytest.raises(SetpointError, match="invalid"):
            position_target_from_local_ned(msg, np.eye(3))
        return
    t = position_target_from_local_ned(msg, rz(1.0))
    for want, got in ((pos, t.pos_enu), (vel, t.vel_enu), (acc, t.acc_enu)):
        np.testing.assert_allclose(got, (NAN, NAN, NAN) if want is None else want, rtol=1e-6, atol=1e-4)
    assert math.isnan(t.yaw_enu) if yaw is None else abs(math.remainder(t.yaw_enu - yaw, math.tau)) < 1e-5
    assert math.isnan(t.yaw_rate_enu) if rate is None else t.yaw_rate_enu == pytest.approx(rate)


def test_body_ned_velocity_turns_with_the_yaw_only_acceleration_with_the_attitude() -> None:
    # facing north (ENU yaw 90 deg) and pitched 30 deg nose down
    R = rz(math.pi / 2) @ ry(math.radians(30))
    vel_only = IGN_POS | IGN_ACC | IGN_YAW
    fwd = position_target_from_local_ned(local(M.MAV_FRAME_BODY_NED, vel_only, vel=(1.0, 0, 0)), R)
    np.testing.assert_allclose(fwd.vel_enu, (0.0, 1.0, 0.0), atol=1e-12)   # level: north, not down
    right = position_target_from_local_ned(local(M.MAV_FRAME_BODY_NED, vel_only, vel=(0, 2.0, 0.5)), R)
    np.testing.assert_allclose(right.vel_enu, (2.0, 0.0, -0.5), atol=1e-12)   # east, descending
    assert not fwd.uses_position and math.isnan(fwd.yaw_enu)
    acc = position_target_from_local_ned(local(M.MAV_FRAME_BODY_NED, IGN_POS | IGN_VEL, acc=(1.0, 0, 0)), R)
    np.testing.assert_allclose(acc.acc_enu, R @ (1.0, 0.0, 0.0), atol=1e-12)   # along the pitched nose
    assert acc.acc_enu[2] < -0.4
    # the yaw of BODY_NED is absolute, as PX4 takes it; the position fields are never used
    yawed = position_target_from_local_ned(local(M.MAV_FRAME_BODY_NED, IGN_POS | IGN_ACC, vel=(1, 0, 0),
                                                 pos=(5, 5, 5), yaw=math.pi), R)
    assert yawed.yaw_enu == pytest.approx(-math.pi / 2) and not yawed.uses_position


@pytest.mark.parametrize(("frame", "mask", "text"), [
    (M.MAV_FRAME_LOCAL_OFFSET_NED, IGN_VEL | IGN_ACC, "coordinate frame 7 unsupported"),
    (M.MAV_FRAME_BODY_OFFSET_NED, IGN_POS | IGN_ACC, "coordinate frame 9 unsupported"),
    (M.MAV_FRAME_BODY_FRD, IGN_POS | IGN_ACC, "coordinate frame 12 unsupported"),
    (M.MAV_FRAME_GLOBAL_INT, IGN_VEL | IGN_ACC, "coordinate frame 5 unsupported"),
    (M.MAV_FRAME_LOCAL_NED, IGN_POS | IGN_VEL, "force not supported"),   # FORCE with an acceleration
    (M.MAV_FRAME_LOCAL_NED, IGN_POS | IGN_VEL | IGN_ACC, "invalid"),
    (M.MAV_FRAME_BODY_NED, IGN_VEL | IGN_ACC, "invalid"),        # a body-frame position is never used
    (M.MAV_FRAME_BODY_NED, 0b100 << 3 | IGN_POS | IGN_ACC, "invalid"),   # one velocity bit: none used
])
def test_local_ned_refusals_in_px4_words(frame: int, mask: int, text: str) -> None:
    with pytest.raises(SetpointError, match=text) as exc:
        position_target_from_local_ned(local(frame, mask | (FORCE if "force" in text else 0)), np.eye(3))
    assert str(exc.value).startswith("SET_POSITION_TARGET_LOCAL_NED")


def test_force_without_acceleration_is_taken_and_non_finite_used_values_refused() -> None:
    t = position_target_from_local_ned(local(M.MAV_FRAME_LOCAL_NED, FORCE | IGN_VEL | IGN_ACC, (1, 1, -2)),
                                       np.eye(3))
    assert t.pos_enu == (1.0, 1.0, 2.0)
    # NaN or infinity where the mask ignores the field: fine; where it uses it: refused
    ok = local(M.MAV_FRAME_LOCAL_NED, IGN_VEL | IGN_ACC | IGN_YAW, (1, 1, -2), (NAN, 0, 0), yaw=NAN)
    assert position_target_from_local_ned(ok, np.eye(3)).pos_enu == (1.0, 1.0, 2.0)
    for bad in (local(M.MAV_FRAME_LOCAL_NED, IGN_VEL | IGN_ACC, (NAN, 1, -2)),
                local(M.MAV_FRAME_LOCAL_NED, IGN_POS | IGN_ACC | IGN_YAW_RATE, vel=(1, 0, 0), yaw=math.inf),
                local(M.MAV_FRAME_BODY_NED, IGN_POS | IGN_ACC, vel=(math.inf, 0, 0))):
        with pytest.raises(SetpointError, match="non-finite"):
            position_target_from_local_ned(bad, np.eye(3))


# --------------------------------------------------------------------------- protocol: GLOBAL_INT


def test_global_int_positions_in_the_fleet_frame_by_altitude_frame() -> None:
    goal_enu = np.array([40.0, -25.0, 12.0])
    lat, lon, amsl = ned_to_geodetic(enu_to_ned(goal_enu), *ORIGIN)
    home_alt = ORIGIN[2] + 0.0
    pos_only = IGN_VEL | IGN_ACC | IGN_YAW_RATE
    amsl_t = position_target_from_global_int(global_int(M.MAV_FRAME_GLOBAL_INT, pos_only, lat, lon, amsl),
                                             ORIGIN, home_alt)
    rel = global_int(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, pos_only, lat, lon, 12.0 - 1.5)
    rel_t = position_target_from_global_int(rel, ORIGIN, home_alt + 1.5)
    for t in (amsl_t, rel_t):
        np.testing.assert_allclose(t.pos_enu, goal_enu, atol=0.015)   # 1e-7 deg on the wire: ~1 cm
        assert t.yaw_enu == pytest.approx(math.pi / 2) and not t.uses_velocity
    # velocity (NED) alone, any frame: the frame matters to the position only, as in PX4
    vel_only = global_int(M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, IGN_POS | IGN_ACC, 0, 0, 0,
                          vel=(1.0, 2.0, -0.5))
    v = position_target_from_global_int(vel_only, ORIGIN, home_alt)
    assert v.vel_enu == (2.0, 1.0, 0.5) and not v.uses_position
    # a partly ignored position is no position
    part = position_target_from_global_int(global_int(M.MAV_FRAME_GLOBAL_INT, 0b100 | IGN_ACC, lat, lon, amsl,
                                                      vel=(0, 0, 0)), ORIGIN, home_alt)
    assert not part.uses_position and part.uses_velocity


@pytest.mark.parametrize(("frame", "mask", "lat", "text"), [
    (M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, IGN_VEL | IGN_ACC, 47.4, "no terrain estimate"),
    (M.MAV_FRAME_LOCAL_NED, IGN_VEL | IGN_ACC, 47.4, "invalid coordinate frame 1"),
    (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, IGN_VEL | IGN_ACC, 47.4, "invalid coordinate frame 3"),
    (M.MAV_FRAME_GLOBAL_INT, IGN_VEL | IGN_ACC, 95.0, "out of range"),
    (M.MAV_FRAME_GLOBAL_INT, IGN_POS | IGN_VEL, 47.4, "force not supported"),
    (M.MAV_FRAME_GLOBAL_INT, IGN_POS | IGN_VEL | IGN_ACC, 47.4, "invalid"),
])
def test_global_int_refusals(frame: int, mask: int, lat: float, text: str) -> None:
    msg = global_int(frame, mask | (FORCE if "force" in text else 0), lat, 8.5, 500.0)
    with pytest.raises(SetpointError, match=text):
        position_target_from_global_int(msg, ORIGIN, ORIGIN[2])


# --------------------------------------------------------------------------- protocol: attitude


def test_attitude_target_as_the_wire_sends_it_and_body_rates() -> None:
    roll, yaw_ned = math.radians(10.0), math.radians(90.0)
    t = attitude_target_from_msg(attitude(ATT_IGN_RATES, q_ned_frd(roll, 0.0, yaw_ned), thrust=0.6))
    assert t.q_enu_flu is not None and t.thrust == 0.6 and math.isnan(t.yaw_rate_enu)
    wire = q_ned_frd(roll, 0.0, yaw_ned)
    np.testing.assert_allclose(quat_enu_flu_to_ned_frd(t.q_enu_flu), wire, atol=1e-12)
    R = quat_to_rotmat(t.q_enu_flu)
    # NED yaw 90 deg is east: the nose (body x) points east; rolled right, the thrust axis leans south
    np.testing.assert_allclose(R[:, 0], (1.0, 0.0, 0.0), atol=1e-12)
    assert R[1, 2] == pytest.approx(-math.sin(roll)) and R[2, 2] == pytest.approx(math.cos(roll))
    ffw = attitude_target_from_msg(attitude(0b011, (1, 0, 0, 0), (9.0, 9.0, 0.3)))
    assert ffw.yaw_rate_enu == pytest.approx(-0.3) and all(map(math.isnan, ffw.rates_flu))
    rates = attitude_target_from_msg(attitude(ATT_IGN_ATTITUDE | 0b100, rates_frd=(0.1, 0.2, 0.3),
                                              thrust=0.4))
    assert rates.q_enu_flu is None and rates.rates_flu == (0.1, -0.2, -0.0) and rates.thrust == 0.4


@pytest.mark.parametrize(("mask", "q", "thrust", "text"), [
    (ATT_IGN_THROTTLE | ATT_IGN_RATES, (1, 0, 0, 0), 0.5, "without thrust"),
    (ATTITUDE_TARGET_THRUST_BODY_SET | ATT_IGN_RATES, (1, 0, 0, 0), 0.5, "thrust_body"),
    (ATT_IGN_ATTITUDE | 0b001, (1, 0, 0, 0), 0.5, "ignores both"),   # body rates need roll and pitch
    (ATT_IGN_RATES, (0, 0, 0, 0), 0.5, "invalid attitude quaternion"),
    (ATT_IGN_RATES, (NAN, 0, 0, 0), 0.5, "invalid attitude quaternion"),
    (ATT_IGN_RATES, (1, 0, 0, 0), NAN, "non-finite thrust"),
])
def test_attitude_refusals(mask: int, q: tuple[float, ...], thrust: float, text: str) -> None:
    with pytest.raises(SetpointError, match=text):
        attitude_target_from_msg(attitude(mask, q, thrust=thrust))


# --------------------------------------------------------------------------- the Autopilot, in the loop


def packed(msg: Any) -> Any:
    """``msg`` as received: its header fields set by packing it as a ground station would."""
    msg.pack(M.MAVLink(None, srcSystem=255, srcComponent=190))
    return msg


class Loop:
    """One ``Autopilot`` flying one ``LockstepSim`` vehicle at 100 Hz, as ``SitlNode`` runs it."""

    def __init__(self, scenario: Any = BIG, alt: float = 8.0) -> None:
        self.sim = LockstepSim(SimConfig(n_vehicles=1, scenario=scenario))
        home = tuple(float(c) for c in self.sim.spawns_enu[0])
        self.ap = Autopilot(AutopilotConfig.from_scenario(scenario, 1, home))
        self.fleet = AutopilotFleet(self.sim, [self.ap])
        self.sim.reset_state(0, [home[0], home[1], alt])
        self.texts: list[str] = []
        self._chunks: dict[int, str] = {}
        self.step(0.0)
        # armed in the air: forced, as the checks want a vehicle on the ground
        self.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196,
                                                 0, 0, 0, 0, 0))
        self.run(0.05)

    def snapshot(self) -> VehicleSnapshot:
        s = self.sim
        return VehicleSnapshot(s.pos_enu[0], s.vel_enu[0], s.R_enu_flu[0], s.omega_flu[0], bool(s.landed[0]),
                               s.acc_enu[0])

    def send(self, msg: Any) -> list[Any]:
        return self.ap.handle(packed(msg), self.sim.t)

    def step(self, dt: float) -> Any:
        """One autopilot tick, its setpoint handed to the simulation, ``dt`` flown; the tick's output."""
        (out,) = self.fleet.step(dt)
        for m in out.messages:
            if m.get_type() == "STATUSTEXT":
                self._statustext(m)
        return out

    def _statustext(self, m: Any) -> None:
        """Every STATUSTEXT into ``texts``, its chunks (MAVLink 2 ``id``) joined."""
        text = m.text.decode() if isinstance(m.text, bytes) else m.text
        if m.id == 0:
            self.texts.append(text)
            return
        self._chunks[m.id] = self._chunks.get(m.id, "") + text
        if len(text) < 50:
            self.texts.append(self._chunks.pop(m.id))

    def run(self, seconds: float, stream: Callable[[], Any] | None = None,
            until: Callable[[], bool] | None = None) -> bool:
        """Fly ``seconds`` (streaming ``stream()`` every tick); True as soon as ``until()`` holds."""
        for _ in range(round(seconds / 0.01)):
            if stream is not None:
                self.send(stream())
            self.step(0.01)
            if until is not None and until():
                return True
        return until is None

    def set_mode_offboard(self) -> int:
        (ack,) = self.send(M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0))
        return int(ack.result)

    @property
    def yaw(self) -> float:
        R = self.sim.R_enu_flu[0]
        return math.atan2(R[1, 0], R[0, 0])


def _kinds(loop: Loop) -> dict[str, Any]:
    """One setpoint of each kind that keeps the vehicle where it is, for ``loop``'s vehicle."""
    p = loop.sim.pos_enu[0]
    lat, lon, amsl = ned_to_geodetic(enu_to_ned(p), *ORIGIN)
    level = q_ned_frd(0.0, 0.0, yaw_enu_to_ned(loop.yaw))
    return {
        "LOCAL_NED position": local(M.MAV_FRAME_LOCAL_NED, IGN_VEL | IGN_ACC | IGN_YAW, tuple(enu_to_ned(p))),
        "BODY_NED velocity": local(M.MAV_FRAME_BODY_NED, IGN_POS | IGN_ACC | IGN_YAW),
        "GLOBAL_INT position": global_int(M.MAV_FRAME_GLOBAL_INT, IGN_VEL | IGN_ACC | IGN_YAW, lat, lon,
                                          amsl),
        "attitude": attitude(ATT_IGN_RATES, level, thrust=0.5),
        "body rates": attitude(ATT_IGN_ATTITUDE, thrust=0.5),
    }


@pytest.mark.parametrize("kind", ["LOCAL_NED position", "BODY_NED velocity", "GLOBAL_INT position",
                                  "attitude", "body rates"])
def test_every_kind_is_a_stream_and_its_loss_fails_safe(kind: str) -> None:
    loop = Loop()
    sp = _kinds(loop)[kind]
    assert loop.set_mode_offboard() == M.MAV_RESULT_TEMPORARILY_REJECTED
    loop.run(0.2, stream=lambda: attitude(ATT_IGN_THROTTLE | ATT_IGN_RATES))   # refused ones are no stream
    assert loop.set_mode_offboard() == M.MAV_RESULT_TEMPORARILY_REJECTED
    loop.run(0.2, stream=lambda: sp)
    assert loop.set_mode_offboard() == M.MAV_RESULT_ACCEPTED and loop.ap.mode_name == "OFFBOARD"
    p0 = loop.sim.pos_enu[0].copy()
    loop.run(1.0, stream=lambda: sp)
    # every one of them holds the vehicle: MPC_THR_HOVER (0.5) is the weight, level at 0.5 it hovers
    assert np.linalg.norm(loop.sim.pos_enu[0] - p0) < 0.1 and np.linalg.norm(loop.sim.vel_enu[0]) < 0.1
    t_last = loop.sim.t
    assert loop.run(2.0, until=lambda: loop.ap.mode_name == "AUTO.LOITER")
    assert loop.ap.failsafe_active and loop.sim.t - t_last == pytest.approx(1.0, abs=0.03)   # COM_OF_LOSS_T
    assert any("offboard lost" in t for t in loop.texts)


def test_attitude_thrust_is_flown_in_weights_of_mpc_thr_hover() -> None:
    loop = Loop()
    level = q_ned_frd(0.0, 0.0, 0.0)
    for hover, thrust, weights in ((0.5, 0.5, 1.0), (0.5, 0.25, 0.5), (0.4, 0.6, 1.5), (0.5, 1.7, 2.0),
                                   (0.5, -0.2, 0.0)):
        loop.ap.params.set("MPC_THR_HOVER", hover)
        loop.send(attitude(0b011, level, (0.0, 0.0, 0.5), thrust=thrust))
        loop.set_mode_offboard()
        out = loop.step(0.0)
        att = out.setpoint.attitude
        assert att is not None and att.thrust_weights == pytest.approx(weights)
        # the yaw-rate feed-forward (about down on the wire) as the body rates of the level attitude
        np.testing.assert_allclose(att.rates_flu, (0.0, 0.0, -0.5), atol=1e-12)
        assert all(map(math.isnan, out.setpoint.pos_enu))
    assert loop.ap.counters.setpoints_clamped == 2        # 1.7 and -0.2 clamped into 0..1
    assert any("thrust 1.7 clamped to 0..1" in t for t in loop.texts)


def test_refusals_are_counted_each_and_announced_once_a_second() -> None:
    loop = Loop()
    before = loop.ap.counters.setpoints_refused
    loop.run(0.5, stream=lambda: local(M.MAV_FRAME_LOCAL_OFFSET_NED, IGN_VEL | IGN_ACC, (1, 0, 0)))
    assert loop.ap.counters.setpoints_refused - before == 50
    assert loop.texts.count("SET_POSITION_TARGET_LOCAL_NED coordinate frame 7 unsupported") == 1
    assert loop.ap.mode_name == "AUTO.LOITER"


def test_every_position_form_is_clamped_into_the_geofence() -> None:
    loop = Loop(PAPER, alt=3.0)
    hi = np.array(PAPER.workspace.max)
    outside_enu = np.array([hi[0] + 20.0, 0.0, 3.0])
    lat, lon, amsl = ned_to_geodetic(enu_to_ned(outside_enu), PAPER.origin.lat_deg, PAPER.origin.lon_deg,
                                     PAPER.origin.alt_m)
    loop.send(global_int(M.MAV_FRAME_GLOBAL_INT, IGN_VEL | IGN_ACC | IGN_YAW_RATE, lat, lon, amsl))
    sp = loop.ap._offboard.setpoint
    assert sp.pos_enu[0] == pytest.approx(hi[0] - 0.3) and sp.pos_enu[2] == pytest.approx(3.0, abs=0.02)
    loop.send(local(M.MAV_FRAME_LOCAL_NED, IGN_VEL | IGN_ACC, tuple(enu_to_ned(outside_enu))))
    assert loop.ap._offboard.setpoint.pos_enu[0] == pytest.approx(hi[0] - 0.3)
    assert loop.ap.counters.setpoints_clamped == 2
    # a body-frame velocity toward the fence is stopped at it
    loop.set_mode_offboard()
    east = local(M.MAV_FRAME_BODY_NED, IGN_POS | IGN_ACC | IGN_YAW, vel=(3.0, 0.0, 0.0))   # the nose is east
    loop.run(8.0, stream=lambda: east)
    assert hi[0] - 1.0 < loop.sim.pos_enu[0, 0] < hi[0] and abs(loop.sim.vel_enu[0, 0]) < 0.1


def test_an_attitude_leaving_the_uploaded_fence_is_caught_by_its_breach_failsafe() -> None:
    loop = Loop(BIG, alt=5.0)
    home = loop.sim.pos_enu[0, :2].copy()
    loop.ap.fence = UploadedFence(inclusion_circles=[(home, 4.0)])   # GF_ACTION 2: Hold
    yaw_ned = yaw_enu_to_ned(loop.yaw)
    # pitched 15 deg nose down toward the fence, the thrust raised to hold the altitude
    lean = attitude(ATT_IGN_RATES, q_ned_frd(0.0, math.radians(-15.0), yaw_ned), thrust=0.5 / math.cos(0.26))
    loop.run(0.1, stream=lambda: lean)
    assert loop.set_mode_offboard() == M.MAV_RESULT_ACCEPTED
    assert loop.run(6.0, stream=lambda: lean, until=lambda: loop.ap.mode_name == "AUTO.LOITER")
    assert any("Geofence breached" in t for t in loop.texts)
    out = math.dist(loop.sim.pos_enu[0, :2], home)
    speed = float(np.linalg.norm(loop.sim.vel_enu[0]))
    assert 4.0 <= out < 4.5 and speed > 3.0
    # Hold flies the position path again, though the attitude stream goes on: the vehicle brakes
    # within what MPC_ACC_HOR allows (its reference brakes at 80 % of it) and stays
    loop.run(4.0, stream=lambda: lean)
    assert loop.ap.mode_name == "AUTO.LOITER" and np.linalg.norm(loop.sim.vel_enu[0]) < 0.2
    brake_m = speed**2 / (2 * 0.8 * loop.ap.params["MPC_ACC_HOR"])
    assert math.dist(loop.sim.pos_enu[0, :2], home) < out + brake_m + 0.5


def test_body_velocity_with_a_yaw_rate_turns_at_that_rate() -> None:
    loop = Loop()
    turn = local(M.MAV_FRAME_BODY_NED, IGN_POS | IGN_ACC | IGN_YAW, vel=(1.0, 0.0, 0.0),
                 rate=math.radians(30))
    loop.run(0.05, stream=lambda: turn)
    assert loop.set_mode_offboard() == M.MAV_RESULT_ACCEPTED
    loop.run(4.5, stream=lambda: turn)   # the heading loop is slow to settle (k_R z = 0.15)
    yaws = []
    for _ in range(3):
        loop.run(0.5, stream=lambda: turn)
        yaws.append(loop.yaw)
    rate = -np.diff(np.unwrap(yaws)).mean() / 0.5       # clockwise on the wire: yaw ENU falls
    assert math.degrees(rate) == pytest.approx(30.0, abs=1.0)
    # the velocity follows the nose round the turn, at 1 m/s
    nose = loop.sim.R_enu_flu[0][:, 0]
    v = loop.sim.vel_enu[0]
    assert np.linalg.norm(v[:2]) == pytest.approx(1.0, abs=0.1) and float(np.dot(v[:2], nose[:2])) > 0.9


def test_an_axis_with_an_acceleration_alone_is_flown_on_the_acceleration() -> None:
    loop = Loop()
    # east (NED y) at 1 m/s^2, the altitude held by position, north held by velocity 0
    z = float(loop.sim.pos_enu[0, 2])
    push = local(M.MAV_FRAME_LOCAL_NED, 0b011 | 0b110 << 3 | 0b101 << 6 | IGN_YAW, (0, 0, -z), (0, 0, 0),
                 (0, 1.0, 0))
    loop.run(0.05, stream=lambda: push)
    assert loop.set_mode_offboard() == M.MAV_RESULT_ACCEPTED
    loop.run(1.0, stream=lambda: push)
    v0 = float(loop.sim.vel_enu[0, 0])
    loop.run(2.0, stream=lambda: push)
    # the east speed grows at 1 m/s^2, not damped toward a speed
    assert (float(loop.sim.vel_enu[0, 0]) - v0) / 2.0 == pytest.approx(1.0, abs=0.05)
    assert abs(float(loop.sim.vel_enu[0, 1])) < 0.05 and abs(float(loop.sim.pos_enu[0, 2]) - z) < 0.05


def test_body_rates_are_flown_by_the_rate_loop() -> None:
    loop = Loop()
    roll = attitude(ATT_IGN_ATTITUDE, rates_frd=(math.radians(20), 0.0, 0.0), thrust=0.5)
    loop.run(0.05, stream=lambda: roll)
    assert loop.set_mode_offboard() == M.MAV_RESULT_ACCEPTED
    loop.run(0.3, stream=lambda: roll)
    w = []
    for _ in range(5):
        loop.run(0.1, stream=lambda: roll)
        w.append(loop.sim.omega_flu[0].copy())
    np.testing.assert_allclose(np.mean(w, axis=0), (math.radians(20), 0.0, 0.0), atol=math.radians(1.0))
    q = rotmat_to_quat(loop.sim.R_enu_flu[0])
    assert q[1] > 0.1      # rolled right by now (about body x forward), as the rate said


_F = st.floats(allow_nan=True, allow_infinity=True, width=32)
_MASK = st.integers(0, 0xFFFF)
_FRAME = st.sampled_from([0, 1, 3, 5, 6, 7, 8, 9, 11, 12, 21])


def _fuzz_messages() -> st.SearchStrategy[Any]:
    def loc(frame: int, mask: int, v: list[float]) -> Any:
        return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *v)

    def glo(frame: int, mask: int, lat: int, lon: int, v: list[float]) -> Any:
        return M.MAVLink_set_position_target_global_int_message(0, 1, 1, frame, mask, lat, lon, *v)

    def att(mask: int, q: list[float], v: list[float]) -> Any:
        return M.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, *v)

    i32 = st.integers(-2**31, 2**31 - 1)
    return st.one_of(
        st.builds(loc, _FRAME, _MASK, st.lists(_F, min_size=11, max_size=11)),
        st.builds(glo, _FRAME, _MASK, i32, i32, st.lists(_F, min_size=9, max_size=9)),
        st.builds(att, st.integers(0, 255), st.lists(_F, min_size=4, max_size=4),
                  st.lists(_F, min_size=4, max_size=4)),
        st.just(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)),
    )


_FUZZ_LOOP: list[Loop] = []


@settings(derandomize=True, max_examples=150, deadline=None)
@given(st.lists(_fuzz_messages(), min_size=1, max_size=12))
def test_any_setpoint_message_is_flown_or_refused_never_a_crash(msgs: list[Any]) -> None:
    """Whatever the frame, mask and values: the handler answers, each setpoint is finite or NaN (its "not
    used"), an attitude's quaternion is a unit one and its thrust in 0..2 weights, the simulation takes it."""
    if not _FUZZ_LOOP:
        _FUZZ_LOOP.append(Loop())
    loop = _FUZZ_LOOP[0]
    loop.sim.reset_state(0, [2.5, 2.0, 8.0])
    # in OFFBOARD, so that what is taken is flown
    loop.send(attitude(ATT_IGN_RATES))
    loop.set_mode_offboard()
    for m in msgs:
        loop.send(m)
        out = loop.step(0.01)
        sp = out.setpoint
        assert not np.isinf([*sp.pos_enu, *sp.vel_enu, *sp.acc_enu, sp.yaw_enu, sp.yaw_rate_enu]).any()
        if sp.attitude is not None:
            assert 0.0 <= sp.attitude.thrust_weights <= 2.0 and np.isfinite(sp.attitude.rates_flu).all()
            q = sp.attitude.q_enu_flu
            assert q is None or np.linalg.norm(q) == pytest.approx(1.0)
    assert np.isfinite(loop.sim.pos_enu[0]).all()


# --------------------------------------------------------------------------- MAVSDK against sitl-sim

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    Attitude,
    OffboardAsync,
    PositionGlobalYaw,
    VelocityBodyYawspeed,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

ROLL_DEG = 10.0
SETTLED_M = 0.05


async def window(gen: AsyncIterator[Any], seconds: float) -> list[tuple[float, Any]]:
    """(s since the window opened, item) of what a stream yields over ``seconds``, the stream closed after."""
    out: list[tuple[float, Any]] = []
    t0 = time.monotonic()

    async def scan() -> None:
        async for item in gen:
            t = time.monotonic() - t0
            out.append((t, item))
            if t >= seconds:
                return

    try:
        await asyncio.wait_for(scan(), seconds + 5.0)
    except TimeoutError:
        pytest.fail(f"a telemetry stream went silent within a {seconds} s window")
    finally:
        await gen.aclose()
    return out


def ned_vel(pv: Any) -> np.ndarray:
    return np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])


def ned_pos(pv: Any) -> np.ndarray:
    return np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])


async def flight(port: int) -> dict[str, Any]:
    """Take off, then body velocity forward and right, a 10 deg roll, a GLOBAL_INT position; the figures."""
    out: dict[str, Any] = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        system = await connect_autopilot(sdk, port)
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await first(tel.subscribe_health(), lambda h: bool(h.is_armable and h.is_global_position_ok), 15,
                    "health ok")
        await act.arm()
        await act.takeoff()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20, "Hold after takeoff")
        att = await first(tel.subscribe_attitude_euler(), lambda a: True, 5, "attitude")
        heading = att.yaw_deg   # the spawn heading: east (NED 90 deg)
        out["heading_deg"] = heading

        # body velocity: 1 m/s forward, then 1 m/s right, each measured once within 5 cm/s of
        # where the nose points (east, NED yaw 90 deg: forward is east, right is south)
        await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        await off.start()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5, "OFFBOARD")
        for name, cmd, want in (("forward", VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
                                ("right", VelocityBodyYawspeed(0.0, 1.0, 0.0, 0.0), (-1.0, 0.0, 0.0))):
            t0 = time.monotonic()
            await off.set_velocity_body(cmd)
            await first(tel.subscribe_position_velocity_ned(),
                        lambda p, w=want: float(np.linalg.norm(ned_vel(p) - w)) < 0.05, 5,
                        f"body velocity {name} along the vehicle's axis")
            out[f"settle_{name}"] = time.monotonic() - t0
            samples = await window(tel.subscribe_position_velocity_ned(), 0.5)
            out[f"vel_{name}"] = [ned_vel(p) for _, p in samples]
        pv = await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "position")
        start_ned = ned_pos(pv)
        out["start_ned"] = start_ned

        # attitude: roll 10 deg right at the same heading, the thrust raised to carry the weight;
        # the attitude from the command on (its step response), the velocity gained over it
        thrust = 0.5 / math.cos(math.radians(ROLL_DEG))
        v_before = ned_vel(await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "velocity"))
        await off.set_attitude(Attitude(ROLL_DEG, 0.0, heading, thrust))
        out["attitude"] = [(t, a.roll_deg, a.pitch_deg, a.yaw_deg)
                           for t, a in await window(tel.subscribe_attitude_euler(), 1.5)]
        pv = await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "velocity")
        out["attitude_dv_ned"] = ned_vel(pv) - v_before
        out["attitude_dz"] = pv.position.down_m - start_ned[2]

        # GLOBAL_INT: back to where the attitude phase began, by latitude, longitude, height above home
        o = BIG.origin
        lat, lon, _ = ned_to_geodetic(start_ned, o.lat_deg, o.lon_deg, o.alt_m)
        home_up = BIG.spawns[0][2]
        goal = PositionGlobalYaw(float(lat), float(lon), float(-start_ned[2] - home_up), heading,
                                 PositionGlobalYaw.AltitudeType.REL_HOME)
        t0 = time.monotonic()
        await off.set_position_global(goal)
        inside_since: list[float] = []

        def settled(p: Any) -> bool:
            """Within SETTLED_M of the goal, slower than 0.1 m/s, for the last second."""
            if np.linalg.norm(ned_pos(p) - start_ned) >= SETTLED_M or np.linalg.norm(ned_vel(p)) >= 0.1:
                inside_since.clear()
                return False
            inside_since[:1] = inside_since[:1] or [time.monotonic()]
            return time.monotonic() - inside_since[0] >= 1.0

        await first(tel.subscribe_position_velocity_ned(), settled, 20, "GLOBAL_INT position held")
        out["global_s"] = inside_since[0] - t0
        out["global_err"] = [float(np.linalg.norm(ned_pos(p) - start_ned))
                             for _, p in await window(tel.subscribe_position_velocity_ned(), 1.0)]
        await off.stop()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5, "Hold after stop")
    return out


@pytest.fixture(scope="module")
def flown() -> Iterator[dict[str, Any]]:
    with SitlProcess(1, args=["--scenario", "big"], listen_offboard=False, listen_gcs=False) as sitl:
        out = asyncio.run(flight(sitl.port(0)))
        assert sitl.stop() == 0
    yield out


@pytest.mark.timeout(90)
def test_mavsdk_body_velocity_moves_along_the_vehicles_axes(flown: dict[str, Any]) -> None:
    assert flown["heading_deg"] == pytest.approx(90.0, abs=1.0)
    # nose east: forward is east, right is south (a body frame taken for NED would fly north, east)
    for name, want in (("forward", (0.0, 1.0, 0.0)), ("right", (-1.0, 0.0, 0.0))):
        err = [float(np.linalg.norm(v - want)) for v in flown[f"vel_{name}"]]
        print(f"body velocity {name} 1 m/s: within 0.05 m/s after {flown[f'settle_{name}']:.2f} s; then "
              f"error mean {np.mean(err):.3f} m/s, max {max(err):.3f} m/s over {len(err)} samples")
        assert max(err) < 0.1


@pytest.mark.timeout(90)
def test_mavsdk_attitude_is_held_by_the_attitude_loop(flown: dict[str, Any]) -> None:
    a = np.array(flown["attitude"])
    t, err = a[:, 0], np.abs(a[:, 1:] - (ROLL_DEG, 0.0, flown["heading_deg"]))
    outside = np.flatnonzero(err[:, 0] >= 1.0)
    settle_s = float(t[outside[-1] + 1]) if len(outside) else 0.0   # roll within 1 deg from then on
    held = err[t >= 0.7]
    print(f"attitude roll {ROLL_DEG:g} deg: within 1 deg after {settle_s:.2f} s; from 0.7 s on roll error "
          f"max {held[:, 0].max():.2f} deg, pitch {held[:, 1].max():.2f} deg, yaw {held[:, 2].max():.2f} deg "
          f"over {len(held)} samples; velocity change {np.round(flown['attitude_dv_ned'], 2).tolist()} m/s "
          f"NED in {t[-1]:.1f} s, height change {-flown['attitude_dz']:.2f} m")
    assert len(outside) and settle_s < 0.7 and len(held) >= 10
    assert held[:, 0].max() < 2.0 and held[:, 1].max() < 2.0 and held[:, 2].max() < 2.0
    # rolled right with the nose east, the vehicle accelerates south (g tan 10 deg ~ 1.7 m/s^2)
    dv = flown["attitude_dv_ned"]
    assert dv[0] < -1.5 and abs(dv[1]) < 0.3
    assert abs(flown["attitude_dz"]) < 0.5


@pytest.mark.timeout(90)
def test_mavsdk_global_position_is_flown_to(flown: dict[str, Any]) -> None:
    err = flown["global_err"]
    print(f"GLOBAL_INT position (relative altitude), {np.linalg.norm(flown['start_ned'][:2]):.1f} m from "
          f"home: within {SETTLED_M} m for good {flown['global_s']:.1f} s after the command; then error mean "
          f"{np.mean(err):.3f} m, max {max(err):.3f} m over {len(err)} samples")
    assert max(err) < 0.05
