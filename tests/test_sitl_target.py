"""The target (paper §V, Fig. 5): closed-form unicycle phases and waypoint paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.world import TargetPhase, TargetSpec, load_scenario
from sitl_sim.target import TargetPath

PAPER = load_scenario("paper")


def _euler_unicycle(spec: TargetSpec, t_end: float, h: float = 2e-3) -> np.ndarray:
    """Reference: midpoint-rule integration of the unicycle ODE, positions at t_end."""
    x, y, th = *spec.start, spec.heading_rad
    t = 0.0
    bounds = np.cumsum([p.duration_s for p in spec.phases])
    while t < t_end - 1e-12:
        k = int(np.searchsorted(bounds, t, side="right"))
        ph = spec.phases[min(k, len(spec.phases) - 1)]
        step = min(h, t_end - t, bounds[k] - t if k < len(bounds) else h)
        mid = th + 0.5 * ph.turn_rate_rad_s * step
        x += ph.speed_m_s * step * math.cos(mid)
        y += ph.speed_m_s * step * math.sin(mid)
        th += ph.turn_rate_rad_s * step
        t += step
    return np.array([x, y])


def test_paper_phases_speeds_and_turn_rates() -> None:
    path = TargetPath(PAPER.target)
    for t, v, w in ((3.0, 1.1, -0.08), (8.0, 1.8, -0.43), (13.0, 1.5, 0.65), (40.0, 1.5, 0.5)):
        _, vel = path.state(t)
        assert np.linalg.norm(vel) == pytest.approx(v, rel=1e-12)
        dh = (path.heading(t + 1e-3) - path.heading(t - 1e-3)) / 2e-3
        assert dh == pytest.approx(w, rel=1e-9)
        assert math.atan2(vel[1], vel[0]) == pytest.approx(math.remainder(path.heading(t), 2 * math.pi))


@pytest.mark.parametrize("t_end", [2.5, 6.0, 11.5, 15.0, 30.0])
def test_closed_form_matches_integration(t_end: float) -> None:
    path = TargetPath(PAPER.target)
    pos, _ = path.state(t_end)
    np.testing.assert_allclose(pos[:2], _euler_unicycle(PAPER.target, t_end), atol=1e-6)
    assert pos[2] == 0.0


def test_path_is_continuous_and_velocity_is_its_derivative() -> None:
    path = TargetPath(PAPER.target)
    t = np.linspace(0.0, 60.0, 6001)
    pos, vel = path.states(t)
    assert np.abs(np.diff(pos, axis=0)).max() < 1.8 * 0.01 + 1e-9
    fd = (pos[2:] - pos[:-2]) / (t[2:] - t[:-2])[:, None]
    smooth = np.ones(len(t) - 2, dtype=bool)
    for b in (6.0, 11.5, 15.0):   # the velocity jumps at phase changes, by design
        smooth &= np.abs(t[1:-1] - b) > 0.011
    np.testing.assert_allclose(fd[smooth], vel[1:-1][smooth], atol=1e-4)


def test_paper_path_stays_in_the_workspace_and_clear_of_obstacles() -> None:
    path = TargetPath(PAPER.target)
    pos, _ = path.states(np.linspace(0.0, 150.0, 3001))
    assert all(PAPER.workspace.contains(p) for p in pos)
    assert PAPER.obstacle_distance(pos + np.array([0.0, 0.0, 0.5])).min() > 1.0


def test_straight_phase_and_a_finite_last_phase_stops() -> None:
    spec = TargetSpec(start=(1.0, 2.0), heading_rad=math.pi / 2,
                      phases=[TargetPhase(duration_s=2.0, speed_m_s=1.5, turn_rate_rad_s=0.0)])
    path = TargetPath(spec)
    pos, vel = path.state(1.0)
    np.testing.assert_allclose(pos, [1.0, 3.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(vel, [0.0, 1.5, 0.0], atol=1e-12)
    pos, vel = path.state(10.0)
    np.testing.assert_allclose(pos, [1.0, 5.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(vel, 0.0)
    pos, vel = path.state(-1.0)
    np.testing.assert_allclose(pos, [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(vel, 0.0)


def test_waypoints_are_followed_piecewise_linearly() -> None:
    spec = TargetSpec(waypoints=[(0.0, 0.0, 0.0), (2.0, 2.0, 0.0), (4.0, 2.0, 4.0)])
    path = TargetPath(spec)
    pos, vel = path.state(1.0)
    np.testing.assert_allclose(pos, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(vel, [1.0, 0.0, 0.0])
    pos, vel = path.state(3.5)
    np.testing.assert_allclose(pos, [2.0, 3.0, 0.0])
    np.testing.assert_allclose(vel, [0.0, 2.0, 0.0])
    pos, vel = path.state(9.0)
    np.testing.assert_allclose(pos, [2.0, 4.0, 0.0])
    np.testing.assert_array_equal(vel, 0.0)
    assert path.heading(3.0) == pytest.approx(math.pi / 2)


def test_vectorised_positions_equal_the_scalar_path() -> None:
    # The lockstep takes the target for a second of physics steps at once (positions_xy); it must
    # be the same path as position_xy: unicycle phases (turning, straight, stopped, before t = 0)
    # and waypoints (before, between, on and after the knots).
    spec = TargetSpec(start=(1.0, -2.0), heading_rad=0.3,
                      phases=[TargetPhase(duration_s=2.0, speed_m_s=1.0, turn_rate_rad_s=0.0),
                              TargetPhase(duration_s=3.0, speed_m_s=1.5, turn_rate_rad_s=-0.6)])
    waypoints = TargetSpec(waypoints=[(1.0, 0.0, 0.0), (3.0, 4.0, -2.0), (4.0, 4.0, 1.0)])
    t = np.concatenate([np.linspace(-1.0, 80.0, 4001), [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]])
    for path in (TargetPath(PAPER.target), TargetPath(spec), TargetPath(waypoints)):
        scalar = np.array([path.position_xy(x) for x in t])
        np.testing.assert_allclose(path.positions_xy(t), scalar, rtol=0, atol=1e-12)
