"""LockstepSim: the pinned in-process interface (sitl_sim/lockstep.py), no sockets."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from protocol.frames import ned_to_enu
from protocol.mavlink import Setpoint, mavlink, setpoint_from_msg, setpoint_to_msg
from protocol.topics import CountBatch, TargetTrack
from protocol.world import (
    MIN_SPAWN_SEPARATION_M,
    Box,
    Cylinder,
    Sphere,
    TargetSpec,
    load_scenario,
    signed_distance,
)
from sitl_sim.controller import GeometricController, Reference
from sitl_sim.detectors import DetectorModel
from sitl_sim.dynamics import QuadDynamics, make_state
from sitl_sim.lockstep import LockstepSim, ObstacleField, SimConfig, resolve_spawns

PAPER = load_scenario("paper")


def _sim(n: int = 3, **kw) -> LockstepSim:
    return LockstepSim(SimConfig(n_vehicles=n, scenario=PAPER, **kw))


def test_starts_landed_disarmed_at_spawns() -> None:
    sim = _sim()
    assert sim.n == 3 and sim.t == 0.0
    assert sim.sysids.tolist() == [1, 2, 3]
    np.testing.assert_allclose(sim.pos_enu, np.array(PAPER.spawns[:3]))
    assert sim.landed.all() and not sim.armed.any()
    assert sim.R_enu_flu.shape == (3, 3, 3) and sim.omega_flu.shape == (3, 3)
    with pytest.raises(ValueError):
        sim.pos_enu[0, 0] = 1.0   # read-only views


def test_takeoff_hover_land_cycle() -> None:
    sim = _sim()
    sim.set_armed(None, True)
    goal = sim.pos_enu + np.array([0.5, -0.5, 2.0])
    sim.set_setpoints(goal, np.zeros(3), np.zeros(3), np.full(3, 0.3))
    sim.step(7.0)
    assert math.isclose(sim.t, 7.0)
    assert not sim.landed.any()
    np.testing.assert_allclose(sim.pos_enu, goal, atol=0.01)
    np.testing.assert_allclose(sim.yaw_enu, 0.3, atol=0.01)
    # land as PX4 does: descend on a velocity setpoint, position free
    sim.set_setpoints(np.full((3, 3), np.nan), [0.0, 0.0, -0.7], None, None)
    sim.step(4.0)
    assert sim.landed.all()
    np.testing.assert_allclose(sim.pos_enu[:, 2], 0.0, atol=1e-12)
    assert not sim.pop_contacts()   # a 0.7 m/s touch-down is not hard
    sim.set_armed(None, False)
    assert (sim.thrust_n == 0).all()


def test_disarmed_in_air_falls_and_reports_a_hard_touchdown() -> None:
    sim = _sim(1)
    sim.set_armed(0, True)
    sim.reset_state(0, sim.pos_enu + np.array([0, 0, 3.0]))
    sim.set_setpoints(sim.pos_enu, 0, 0, 0)
    sim.step(0.5)
    assert sim.pop_contacts() == [] and not sim.landed[0]
    sim.set_armed(0, False)
    sim.step(1.0)
    assert sim.pos_enu[0, 2] == 0.0 and sim.landed[0]
    kinds = [c.kind for c in sim.pop_contacts()]
    assert kinds == ["ground_hard"]


def test_velocity_only_axes() -> None:
    sim = _sim(1)
    sim.set_armed(0, True)
    sim.reset_state(0, sim.pos_enu + np.array([0, 0, 2.0]))
    sim.set_setpoints([[np.nan, np.nan, 2.0]], [[0.5, 0.0, 0.0]], None, [0.0])
    sim.step(4.0)
    np.testing.assert_allclose(sim.vel_enu[0], [0.5, 0.0, 0.0], atol=0.02)
    assert abs(sim.pos_enu[0, 2] - 2.0) < 0.02


def test_count_batches_sequenced_at_10_hz() -> None:
    sim = _sim(2)
    sim.step(1.0)
    batches = sim.pop_count_batches()
    assert all(isinstance(b, CountBatch) for b in batches)
    assert len(batches) == 20
    for sysid in (1, 2):
        mine = [b for b in batches if b.sysid == sysid]
        assert [b.seq for b in mine] == list(range(10))
        np.testing.assert_allclose([b.t0 for b in mine], np.arange(10) * 0.1, atol=1e-12)
        np.testing.assert_allclose([b.t1 for b in mine], np.arange(1, 11) * 0.1, atol=1e-12)
    assert sim.pop_count_batches() == []


def test_target_track_and_mu() -> None:
    sim = _sim(3)
    sim.step(2.0)
    pos, vel = sim.target_state()
    assert pos[2] == 0.0 and math.isclose(np.linalg.norm(vel), 1.1, rel_tol=1e-9)
    tr = sim.target_track()
    assert isinstance(tr, TargetTrack) and tr.t == sim.t
    np.testing.assert_allclose(tr.pos_enu, pos)   # the paper scenario has no noise
    d2 = np.sum((sim.pos_enu - pos) ** 2, axis=1)
    m = sim.cfg.detector
    np.testing.assert_allclose(sim.mu(), 1 + m.chi_m2 * m.a / (m.beta_cps * (2 * m.chi_m2 + d2)))


def test_bad_config_and_setpoints_are_refused() -> None:
    with pytest.raises(ValueError, match="n_vehicles"):
        SimConfig(n_vehicles=0, scenario=PAPER)
    with pytest.raises(ValueError, match="physics_hz"):
        SimConfig(n_vehicles=1, scenario=PAPER, physics_hz=100.0)
    with pytest.raises(ValueError, match="control_hz"):
        SimConfig(n_vehicles=1, scenario=PAPER, control_hz=300.0)
    with pytest.raises(ValueError, match="first_sysid"):
        SimConfig(n_vehicles=3, scenario=PAPER, first_sysid=254)
    with pytest.raises(ValueError, match="apart"):
        _sim(2, spawns_enu=((0.0, -1.0, 0.0), (0.0, -0.5, 0.0)))
    sim = _sim(1)
    with pytest.raises(ValueError, match="infinite"):
        sim.set_setpoints([[np.inf, 0, 1]], 0, 0, 0)
    with pytest.raises(ValueError, match="shape"):
        sim.set_setpoints(np.zeros((2, 3)), 0, 0, 0)
    with pytest.raises(ValueError, match="dt"):
        sim.step(-1.0)
    with pytest.raises(ValueError, match="vehicle index"):
        sim.set_armed(5, True)
    with pytest.raises(ValueError, match="workspace"):
        sim.reset_state(0, [0.0, 0.0, 50.0])


def test_spawn_grid_for_many_vehicles() -> None:
    pts = resolve_spawns(PAPER, 100)
    assert pts.shape == (100, 3)
    np.testing.assert_allclose(pts[:6], np.array(PAPER.spawns))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(100) * 99
    assert d.min() >= MIN_SPAWN_SEPARATION_M
    assert (PAPER.obstacle_distance(pts + np.array([0, 0, 0.5])) > 0.35).all()
    assert all(PAPER.workspace.contains(p) for p in pts)
    np.testing.assert_array_equal(pts, resolve_spawns(PAPER, 100))
    with pytest.raises(ValueError, match="room"):
        resolve_spawns(PAPER, 400)


def test_spawn_grid_in_a_kilometre_world_is_found_near_the_spawns() -> None:
    # The big world's fence is 6 km wide: the grid is searched outward from the spawns,
    # nearest first as in the paper world, not laid over the whole field.
    big = load_scenario("big")
    pts = resolve_spawns(big, 60)
    np.testing.assert_allclose(pts[:6], np.array(big.spawns))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(60) * 99
    assert d.min() >= MIN_SPAWN_SEPARATION_M
    centre = np.mean(big.spawns, axis=0)
    assert np.linalg.norm(pts[:, :2] - centre[:2], axis=1).max() < 12.0
    np.testing.assert_array_equal(pts, resolve_spawns(big, 60))


def test_nan_yaw_stream_holds_one_heading() -> None:
    sim = _sim(1)
    sim.set_armed(0, True)
    goal = sim.pos_enu + np.array([0.0, 0.0, 2.0])
    sim.reset_state(0, goal)
    sim.set_setpoints(goal, 0, 0, [1.2])
    sim.step(1.0)
    held = float(sim.yaw_enu[0])
    assert abs(sim.omega_flu[0, 2]) > 0.2   # still turning when the NaN stream starts
    for _ in range(250):   # as the autopilot streams: NaN yaw every tick
        sim.set_setpoints(goal, 0, 0, [np.nan])
        sim.step(0.02)
    # back to the heading latched when the stream began (without the latch it coasts on)
    assert abs(float(sim.yaw_enu[0]) - held) < 0.01


def test_obstacle_and_geofence_contacts_are_reported_once_per_entry() -> None:
    sim = _sim(1, spawns_enu=((0.0, -2.0, 0.0),))
    sim.set_armed(0, True)
    # through the box at (0, -4), 4 m tall, at 1.5 m height; then back out and in again
    sim.reset_state(0, [0.0, -2.0, 1.5])
    sim.set_setpoints([[0.0, -4.0, 1.5]], 0, 0, 0)
    sim.step(3.0)
    c = sim.pop_contacts()
    assert [x.kind for x in c] == ["obstacle"]
    assert c[0].sysid == 1 and "obstacles[2]" in c[0].detail and c[0].pos_enu[1] < -2.4
    sim.step(1.0)
    assert sim.pop_contacts() == []   # still inside: no repeat
    sim.set_setpoints([[0.0, -2.0, 1.5]], 0, 0, 0)
    sim.step(3.0)
    # leaving reports the deepest penetration of the whole contact, not the first touch's
    left = sim.pop_contacts()
    assert [x.kind for x in left] == ["obstacle_left"]
    ep = sim.cfg.scenario.obstacles[2]
    face_y = ep.center[1] + ep.size[1] / 2
    # the setpoint sits 1.5 m inside the face: the body went far in, first touch was shallow
    assert c[0].depth_m < 0.1 and left[0].depth_m > 0.5 + c[0].depth_m
    assert left[0].depth_m <= face_y - (-4.0) + sim.cfg.airframe.body_radius_m + 0.1
    assert "obstacles[2]" in left[0].detail and f"deepest {left[0].depth_m:.3f} m inside" in left[0].detail
    assert "left after" in left[0].detail and left[0].t > c[0].t + 1.0
    assert left[0].pos_enu[1] > face_y + sim.cfg.airframe.body_radius_m   # out, with the hysteresis
    sim.set_setpoints([[0.0, -4.0, 1.5]], 0, 0, 0)
    sim.step(3.0)
    assert [x.kind for x in sim.pop_contacts()] == ["obstacle"]
    # above the ceiling of the geofence (moving the vehicle there ends the obstacle contact)
    sim.reset_state(0, [8.0, 8.0 + 1.5, 9.5])
    sim.set_setpoints([[8.0, 9.5, 10.5]], 0, 0, 0)
    sim.step(2.0)
    kinds = [x.kind for x in sim.pop_contacts()]
    assert kinds == ["obstacle_left", "geofence"]


def test_enu_goal_sent_as_ned_mavlink_bytes_is_flown_to() -> None:
    # The wire path without sockets: an ENU goal packed as SET_POSITION_TARGET_LOCAL_NED bytes,
    # parsed back, converted to ENU by protocol/, flown by the lockstep.
    goal_enu = (1.5, -3.0, 2.5)   # east, north, up of the fleet origin
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    wire = setpoint_to_msg(Setpoint(pos_enu=goal_enu, yaw_enu=0.5), target_system=1).pack(tx)
    (msg,) = rx.parse_buffer(wire)
    assert (msg.x, msg.y, msg.z) == pytest.approx((-3.0, 1.5, -2.5))   # NED on the wire
    sp = setpoint_from_msg(msg)
    sim = _sim(1, spawns_enu=((1.5, -1.0, 0.0),))
    sim.set_armed(0, True)
    sim.reset_state(0, [1.5, -1.0, 2.0])
    sim.set_setpoints([sp.pos_enu], None, None, [sp.yaw_enu])
    sim.step(7.0)
    np.testing.assert_allclose(sim.pos_enu[0], goal_enu, atol=0.01)
    assert float(sim.yaw_enu[0]) == pytest.approx(0.5, abs=0.01)
    # and what LOCAL_POSITION_NED would report converts back to the same ENU point
    np.testing.assert_allclose(ned_to_enu(np.array([msg.x, msg.y, msg.z])), goal_enu, atol=1e-6)


def test_target_track_noise_is_seeded_and_has_the_scenario_sigma() -> None:
    noisy = msgspec.structs.replace(
        PAPER, target=msgspec.structs.replace(PAPER.target, noise_pos_m=0.2, noise_vel_m_s=0.1))
    assert isinstance(noisy.target, TargetSpec)
    sim = LockstepSim(SimConfig(n_vehicles=1, scenario=noisy, seed=11))
    true_pos, true_vel = sim.target_state()
    tracks = [sim.target_track() for _ in range(4000)]
    dp = np.array([t.pos_enu for t in tracks]) - true_pos
    dv = np.array([t.vel_enu for t in tracks]) - true_vel
    np.testing.assert_array_equal(dp[:, 2], 0.0)   # a ground vehicle: no height noise
    np.testing.assert_allclose(dp[:, :2].std(axis=0), 0.2, rtol=0.05)
    np.testing.assert_allclose(dv[:, :2].std(axis=0), 0.1, rtol=0.05)
    np.testing.assert_allclose(dp[:, :2].mean(axis=0), 0.0, atol=0.02)
    again = LockstepSim(SimConfig(n_vehicles=1, scenario=noisy, seed=11))
    assert again.target_track() == tracks[0]


def test_obstacle_field_matches_the_scenario_signed_distance() -> None:
    obstacles = [*PAPER.obstacles, Sphere(center=(1.0, 2.0, 3.0), radius=0.7),
                 Cylinder(center=(-2.0, 5.0, 1.0), radius=0.4, height=2.0),
                 Box(center=(3.0, 3.0, 0.5), size=(0.5, 1.0, 1.0))]
    pts = np.random.default_rng(4).uniform([-10, -10, 0], [10, 10, 10], (500, 3))
    field = ObstacleField(obstacles)
    expect = np.stack([signed_distance(o, pts) for o in obstacles], axis=1)
    np.testing.assert_allclose(field.distances(pts), expect, atol=1e-12)
    assert (expect < 0).any() and (expect > 0).any()


def test_target_t0_and_spawns_of_single_vehicle_processes() -> None:
    """Processes of one fleet started apart share the target (target_t0_s) and spawn apart."""
    scn = load_scenario("paper")
    a = LockstepSim(SimConfig(n_vehicles=1, scenario=scn))
    b = LockstepSim(SimConfig(n_vehicles=1, scenario=scn, first_sysid=2, target_t0_s=3.0))
    a.step(3.0)
    pa, va = a.target_state()
    pb, vb = b.target_state()
    np.testing.assert_allclose(pa, pb, atol=1e-9)
    np.testing.assert_allclose(va, vb, atol=1e-9)
    assert int(b.sysids[0]) == 2
    np.testing.assert_allclose(b.spawns_enu[0], scn.spawns[1])
    with pytest.raises(ValueError, match="target_t0_s"):
        SimConfig(n_vehicles=1, scenario=scn, target_t0_s=-1.0)


def _figure_eight(t: float) -> dict[str, np.ndarray]:
    """Gerono lemniscate, 2 m/s peak, with its derivatives up to snap and a swinging yaw."""
    A, B = 2.5, 1.5
    w = 2.0 / math.hypot(A, B)
    d = [np.array([A * w**n * math.sin(w * t + n * math.pi / 2),
                   B / 2 * (2 * w) ** n * math.sin(2 * w * t + n * math.pi / 2), 0.0]) for n in range(5)]
    d[0] = d[0] + [0.0, -2.0, 2.0]
    return {"pos": d[0], "vel": d[1], "acc": d[2], "jerk": d[3], "snap": d[4],
            "yaw": 0.5 * math.sin(w * t), "yaw_rate": 0.5 * w * math.cos(w * t)}


def test_compiled_lockstep_equals_the_step_by_step_public_api() -> None:
    # The lockstep runs many physics steps per call in compiled code; the reference here steps
    # the public per-step API (GeometricController at 250 Hz, mix, QuadDynamics.step at 500 Hz)
    # through the same 3 s of two vehicles on a figure-eight (one offset, one velocity-controlled
    # in z). The lockstep feeds no yaw acceleration forward: neither does this.
    sim = _sim(2, spawns_enu=((0.0, -2.0, 0.0), (3.0, -2.0, 0.0)))
    sim.set_armed(None, True)
    off = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.5]])
    r0 = _figure_eight(0.0)
    sim.reset_state(None, r0["pos"] + off, np.tile(r0["vel"], (2, 1)))
    dyn, ctl = QuadDynamics(sim.cfg.airframe), GeometricController(sim.cfg.airframe)
    X = make_state(sim.pos_enu.copy(), vel_enu=sim.vel_enu.copy(),
                   rotor_n=np.full((2, 4), sim.cfg.airframe.weight_n / 4))
    acc = np.zeros((2, 3))
    dt = 1.0 / sim.cfg.control_hz
    top_speed = 0.0
    for k in range(round(3.0 / dt)):
        r = _figure_eight(k * dt)
        pos = r["pos"] + off
        pos[1, 2] = np.nan
        vel = np.tile(r["vel"], (2, 1))
        ys = np.full(2, r["yaw"])
        rates = np.full(2, r["yaw_rate"])
        sim.set_setpoints(pos, vel, np.tile(r["acc"], (2, 1)), ys, rates,
                          jerk_enu=np.tile(r["jerk"], (2, 1)), snap_enu=np.tile(r["snap"], (2, 1)))
        ref = Reference(pos_enu=pos, vel_enu=vel, acc_enu=np.tile(r["acc"], (2, 1)),
                        jerk_enu=np.tile(r["jerk"], (2, 1)), snap_enu=np.tile(r["snap"], (2, 1)),
                        yaw_enu=ys, yaw_rate=rates, yaw_acc=np.zeros(2))
        out = ctl(X[:, 0:3], X[:, 3:6], acc, X[:, 6:15].reshape(2, 3, 3), X[:, 15:18], ref)
        cmd = dyn.mix(out.thrust_n, out.moment_flu)
        for _ in range(round(sim.cfg.physics_hz / sim.cfg.control_hz)):
            X, res = dyn.step(X, cmd, 1.0 / sim.cfg.physics_hz)
            acc = res.acc_enu
        sim.step(dt)
        top_speed = max(top_speed, float(np.linalg.norm(sim.vel_enu, axis=1).max()))
    assert top_speed > 1.5   # it flew the figure-eight
    np.testing.assert_allclose(sim.pos_enu, X[:, 0:3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.vel_enu, X[:, 3:6], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.R_enu_flu, X[:, 6:15].reshape(2, 3, 3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.omega_flu, X[:, 15:18], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.acc_enu, acc, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sim.thrust_n, dyn.wrench(X)[:, 0], rtol=0, atol=1e-12)


def _eventful_run(seed: int) -> tuple[np.ndarray, list[CountBatch], list[object]]:
    """Ten vehicles for 4 s: circles, one into a box, one over the geofence, one dropped."""
    sim = _sim(10, seed=seed, detector=DetectorModel(beta_cps=40.0))   # a few counts per batch
    sim.set_armed(None, True)
    home = sim.spawns_enu + np.array([0.0, 0.0, 1.5])
    sim.reset_state(None, home)
    sim.reset_state(1, [0.0, -2.0, 1.5])
    sim.reset_state(2, [8.0, 9.5, 9.5])
    batches, contacts = [], []
    for k in range(400):
        t = k * 0.01
        pos = home + 0.3 * np.stack([np.cos(2 * t + np.arange(10)), np.sin(2 * t + np.arange(10)),
                                     np.zeros(10)], axis=1)
        pos[1] = [0.0, -4.0, 1.5]
        pos[2] = [8.0, 9.5, 10.5]
        sim.set_setpoints(pos, None, None, np.full(10, 0.2))
        if k == 100:
            sim.set_armed(3, False)
        sim.step(0.01)
        batches += sim.pop_count_batches()
        contacts += sim.pop_contacts()
    state = np.concatenate([sim.pos_enu, sim.vel_enu, sim.R_enu_flu.reshape(10, 9), sim.omega_flu,
                            sim.acc_enu, sim.thrust_n[:, None]], axis=1)
    return state, batches, contacts


def test_one_seed_gives_bit_identical_runs() -> None:
    a, b = _eventful_run(5), _eventful_run(5)
    assert {c.kind for c in a[2]} == {"obstacle", "geofence", "ground_hard"}
    assert len(a[1]) == 10 * 40 and sum(x.counts for x in a[1]) > 0
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    assert a[2] == b[2]
    other = _eventful_run(6)
    np.testing.assert_array_equal(other[0], a[0])   # the seed draws counts, not physics
    assert [x.counts for x in other[1]] != [x.counts for x in a[1]]


def test_full_thrust_climb_with_a_side_step_and_a_yaw_step_keeps_its_attitude() -> None:
    # Climbing with 13 m/s² of upward acceleration asked (the rotors near their top), a 2 m/s²
    # step sideways and a 90° heading step at once: the yaw demand saturates the rotors. Yaw
    # must give way first (and the collective be lowered), so the tilt is the one the same
    # flight has without the heading step: a rotor clipped on its own would lose roll/pitch
    # moment to yaw (30° of tilt, above 10° for 1.1 s, 0.64 m of drift off the track in y).
    def fly(yaw: float) -> tuple[list[float], list[float], float]:
        sim = _sim(1, spawns_enu=((0.0, -2.0, 0.0),))
        sim.set_armed(0, True)
        sim.reset_state(0, [0.0, -2.0, 3.0])
        free = [[np.nan, np.nan, np.nan]]
        tilt, drift = [], []
        for k in range(200):
            acc = [[2.0, 0.0, 13.0]] if k < 60 else [[0.0, 0.0, 0.0]]
            sim.set_setpoints(free, [[0.0, 0.0, 1.0]], acc, [yaw])
            sim.step(0.01)
            tilt.append(math.degrees(math.acos(float(sim.R_enu_flu[0, 2, 2]))))
            drift.append(abs(float(sim.pos_enu[0, 1]) + 2.0))
        assert not sim.pop_contacts()
        return tilt, drift, float(sim.yaw_enu[0])

    tilt, drift, yaw = fly(math.pi / 2)
    tilt0, _, _ = fly(0.0)
    assert max(tilt) < max(tilt0) + 2.0, (max(tilt), max(tilt0))
    assert 0.01 * sum(t > 10.0 for t in tilt) < 0.8
    assert max(drift) < 0.1, max(drift)
    assert yaw > 0.6            # the turn goes on, with what yaw is left


def test_jerk_and_snap_not_given_are_zero_not_estimated() -> None:
    # An acceleration step every 10 ms (a planner's output): without jerk/snap the runs equal
    # ones given explicit zeros bit for bit, and differ from one given non-zero jerk (so the
    # argument is still fed forward when given).
    def fly(**kw: np.ndarray) -> np.ndarray:
        sim = _sim(1, spawns_enu=((0.0, -2.0, 0.0),))
        sim.set_armed(0, True)
        sim.reset_state(0, [0.0, -2.0, 2.0])
        for k in range(50):
            sim.set_setpoints([[0.0, -2.0, 2.0]], 0, [[5.0 * (k % 2), 0.0, 0.0]], [0.0], [0.0], **kw)
            sim.step(0.01)
        return np.concatenate([sim.pos_enu[0], sim.omega_flu[0]])

    zero = np.zeros((1, 3))
    np.testing.assert_array_equal(fly(), fly(jerk_enu=zero, snap_enu=zero))
    assert not np.array_equal(fly(), fly(jerk_enu=np.array([[2.0, 0.0, 0.0]]), snap_enu=zero))
