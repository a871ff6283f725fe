"""Navigation function (eq. 7) on the paper's star world: gradient, boundary values, numerics."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.core.navigation import NavigationFunction
from protocol.world import Box, Cylinder, Scenario, Sphere, Workspace, load_scenario

PAPER = (50.0, 1e16, 1.0)      # κ and λ of the authors' code, this module's λ_sq
MODERATE = (4.0, 1e3, 1.0)     # where φ itself (not only log φ) resolves everywhere


@pytest.fixture(scope="module")
def world() -> Scenario:
    return load_scenario("paper")


def _free_points(nav: NavigationFunction, rng: np.random.Generator, n: int, margin: float) -> np.ndarray:
    """Random points at least ``margin`` m inside every inflated boundary."""
    ws = nav.world.workspace
    out = np.empty((0, 3))
    while len(out) < n:
        p = rng.uniform(ws.min, ws.max, (4 * n, 3))
        c, _ = nav.clearance(p)
        out = np.vstack([out, p[c.min(axis=1) > margin]])
    return out[:n]


def _fd_gradient(f, x: np.ndarray, g: np.ndarray, h: float) -> np.ndarray:
    """Fourth-order central differences (truncation error O(h⁴), so h can stay large enough
    for rounding not to matter)."""
    cols = []
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = h
        cols.append((8 * (f(x + dx, g) - f(x - dx, g)) - (f(x + 2 * dx, g) - f(x - 2 * dx, g))) / (12 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("params", [PAPER, MODERATE], ids=["paper", "moderate"])
def test_gradient_matches_central_differences(world: Scenario, params: tuple[float, float, float]) -> None:
    nav = NavigationFunction(world, *params)
    rng = np.random.default_rng(11)
    x = _free_points(nav, rng, 300, margin=0.05)
    g = _free_points(nav, rng, 300, margin=0.05)
    far = np.linalg.norm(x - g, axis=1) > 0.1
    x, g = x[far], g[far]
    ev = nav.evaluate(x, g)
    assert ev.free.all()
    # log φ resolves the gradient even where φ rounds to 1 (κ = 50 far from the goal):
    # ∇ log φ = ∇φ / φ, with φ from an independent code path (the value).
    fd_log = _fd_gradient(nav.log_value, x, g, 1e-4)
    an_log = ev.gradient_enu / ev.phi[:, None]
    rel = np.linalg.norm(fd_log - an_log, axis=1) / np.linalg.norm(an_log, axis=1)
    assert rel.max() < 1e-6
    if params is MODERATE:
        fd = _fd_gradient(nav.value, x, g, 1e-4)
        rel = np.linalg.norm(fd - ev.gradient_enu, axis=1) / np.linalg.norm(ev.gradient_enu, axis=1)
        assert rel.max() < 1e-6
    # The unit descent direction is −∇φ/‖∇φ‖.
    unit = -ev.gradient_enu / np.linalg.norm(ev.gradient_enu, axis=1, keepdims=True)
    np.testing.assert_allclose(ev.descent_enu, unit, atol=1e-12)


def _boundary_points(nav: NavigationFunction, centres: np.ndarray, index: int,
                     rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on the free side of inflated boundary ``index`` (within 1e-13 m) and 1 nm beyond
    it: bisection of its clearance along random rays from ``centres`` (inside the obstacle /
    the geofence)."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    lo, hi = np.zeros(n), np.full(n, 30.0)
    for _ in range(100):
        mid = (lo + hi) / 2
        c, _ = nav.clearance(centres + mid[:, None] * u)
        # The clearance is negative at an obstacle's centre, positive at the geofence's.
        past = c[:, index] > 0.0 if index else ~(c[:, index] > 0.0)
        lo, hi = np.where(past, lo, mid), np.where(past, mid, hi)
    if index:       # free beyond hi; a nanometre short of lo is inside the obstacle
        return centres + hi[:, None] * u, centres + (lo - 1e-9)[:, None] * u
    return centres + lo[:, None] * u, centres + (hi + 1e-9)[:, None] * u


def test_phi_is_one_on_every_boundary(world: Scenario) -> None:
    # κ = 2, λ = 1 makes the layer in which φ rises to 1 wide enough to resolve in floating
    # point (at κ = 50 it is thinner than 1e-16 m near the goal); on the far side of the
    # boundary φ is 1 by definition for every κ.
    nav = NavigationFunction(world, 2.0, 1.0, 1.0)
    paper = NavigationFunction(world, *PAPER)
    rng = np.random.default_rng(5)
    ws = world.workspace
    goal = np.array([2.0, 1.0, 5.0])
    checked = 0
    for index in range(len(world.obstacles) + 1):
        centre = np.add(ws.min, ws.max) / 2 if index == 0 else world.obstacles[index - 1].center
        inner, outer = _boundary_points(nav, np.tile(centre, (200, 1)), index, rng, 200)
        c, _ = nav.clearance(inner)
        alone = np.delete(c, index, axis=1).min(axis=1) > 0.05   # not where two boundaries meet
        assert alone.sum() > 50
        assert np.all(np.abs(c[alone, index]) < 1e-12)
        ev = nav.evaluate(inner[alone], goal)
        assert ev.free.all()
        assert np.all(ev.phi >= 1.0 - 1e-9) and np.all(ev.log_phi < 0.0)
        np.testing.assert_array_equal(paper.value(outer[alone], goal), 1.0)
        # Approaching the boundary along the ray, φ increases to 1.
        step_in = (inner[alone] - np.asarray(centre)) * (-1 if index == 0 else 1)
        step_in /= np.linalg.norm(step_in, axis=1, keepdims=True)
        gaps = [-nav.log_value(inner[alone] + e * step_in, goal) for e in (1e-2, 1e-4, 1e-6)]
        assert np.all(gaps[0] > gaps[1]) and np.all(gaps[1] > gaps[2])
        checked += int(alone.sum())
    assert checked > 1000


def test_phi_below_one_inside_and_zero_only_at_goal(world: Scenario) -> None:
    for params in (PAPER, MODERATE):
        nav = NavigationFunction(world, *params)
        rng = np.random.default_rng(8)
        x = _free_points(nav, rng, 2000, margin=1e-3)
        g = _free_points(nav, rng, 2000, margin=0.01)
        ev = nav.evaluate(x, g)
        assert ev.free.all()
        assert np.all(ev.log_phi < 0.0)          # φ < 1 strictly (log resolves φ ≈ 1 - 1e-20)
        assert np.all(ev.phi > 0.0)              # and zero nowhere but at the goal
        at_goal = nav.evaluate(g, g)
        assert np.all(at_goal.phi == 0.0)
        assert np.all(at_goal.log_phi == -np.inf)
        np.testing.assert_array_equal(at_goal.gradient_enu, 0.0)
        # The goal is the unique minimum among nearby points.
        near = g + rng.normal(scale=0.05, size=g.shape)
        assert np.all(nav.value(near, g) > 0.0)


@pytest.mark.parametrize("lam", [1e16, 1e300])
def test_numerics_stay_finite_at_extreme_parameters(world: Scenario, lam: float) -> None:
    nav = NavigationFunction(world, 50.0, lam, 4e5)
    rng = np.random.default_rng(3)
    x = _free_points(nav, rng, 500, margin=1e-6)
    g = _free_points(nav, rng, 500, margin=1e-3)
    with np.errstate(over="raise", invalid="raise", divide="raise"):  # underflow to 0 is benign
        ev = nav.evaluate(x, g)
    assert np.all(np.isfinite(ev.phi)) and np.all(np.isfinite(ev.log_phi))
    assert np.all(np.isfinite(ev.gradient_enu))
    np.testing.assert_allclose(np.linalg.norm(ev.descent_enu, axis=1), 1.0, rtol=1e-12)


def test_inflated_obstacles_cover_the_real_solids(world: Scenario) -> None:
    nav = NavigationFunction(world, *PAPER)
    rng = np.random.default_rng(4)
    for ob in world.obstacles:
        half = np.asarray(ob.size) / 2
        p = ob.center + rng.uniform(-1.5, 1.5, (4000, 3)) * half
        c, _ = nav.clearance(p)
        free = c.min(axis=1) > 0.0
        assert np.all(world.obstacle_distance(p[free]) > 0.99 * nav.clearance_m)


def test_points_outside_the_free_space_are_flagged(world: Scenario) -> None:
    nav = NavigationFunction(world, *PAPER)
    inside_box = np.array([0.0, -4.0, 1.0])
    outside_fence = np.array([0.0, 0.0, 12.0])
    ev = nav.evaluate(np.stack([inside_box, outside_fence]), np.array([2.0, 1.0, 5.0]))
    assert not ev.free.any()
    np.testing.assert_array_equal(ev.phi, 1.0)
    assert np.all(np.isnan(ev.gradient_enu))
    np.testing.assert_array_equal(ev.descent_enu, 0.0)


def test_bad_input_is_refused(world: Scenario) -> None:
    nav = NavigationFunction(world, *PAPER)
    with pytest.raises(ValueError, match="finite"):
        nav.value([np.nan, 0.0, 1.0], [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        nav.value([0.0, 1.0], [0.0, 0.0, 1.0])
    for kwargs in ({"kappa": 0.5}, {"lam": -1.0}, {"lam_sq": float("nan")}):
        args = dict(zip(("kappa", "lam", "lam_sq"), PAPER, strict=True)) | kwargs
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            NavigationFunction(world, **args)
    with pytest.raises(ValueError, match="squircle_s"):
        NavigationFunction(world, *PAPER, squircle_s=1.0)
    overlapping = Scenario(workspace=Workspace(min=(-5.0, -5.0, 0.0), max=(5.0, 5.0, 5.0)),
                           obstacles=[Box(center=(0.0, 0.0, 2.0), size=(1.0, 1.0, 1.0)),
                                      Box(center=(1.2, 0.0, 2.0), size=(1.0, 1.0, 1.0))])
    with pytest.raises(ValueError, match="overlap"):
        NavigationFunction(overlapping, *PAPER)


def test_cylinders_and_spheres_are_supported(world: Scenario) -> None:
    scn = Scenario(workspace=Workspace(min=(-6.0, -6.0, 0.0), max=(6.0, 6.0, 6.0)),
                   obstacles=[Cylinder(center=(2.0, 0.0, 1.5), radius=0.6, height=3.0),
                              Sphere(center=(-2.0, 1.0, 3.0), radius=0.8),
                              Box(center=(0.0, -3.0, 1.0), size=(1.0, 2.0, 2.0))])
    nav = NavigationFunction(scn, *PAPER)
    rng = np.random.default_rng(21)
    x = _free_points(nav, rng, 200, margin=0.05)
    g = _free_points(nav, rng, 200, margin=0.05)
    keep = np.linalg.norm(x - g, axis=1) > 0.1
    x, g = x[keep], g[keep]
    ev = nav.evaluate(x, g)
    assert ev.free.all() and np.all(scn.obstacle_distance(x) > 0.99 * nav.clearance_m)
    fd_log = _fd_gradient(nav.log_value, x, g, 1e-4)
    an_log = ev.gradient_enu / ev.phi[:, None]
    rel = np.linalg.norm(fd_log - an_log, axis=1) / np.linalg.norm(an_log, axis=1)
    assert rel.max() < 1e-6
    floating = Scenario(workspace=scn.workspace, obstacles=[Sphere(center=(0.0, 0.0, 0.5), radius=0.4)])
    with pytest.raises(ValueError, match="cannot be merged"):
        NavigationFunction(floating, *PAPER)


def test_retract_moves_points_into_the_free_space_and_leaves_free_ones(world: Scenario) -> None:
    nav = NavigationFunction(world, *PAPER)
    rng = np.random.default_rng(6)
    free = _free_points(nav, rng, 100, margin=0.05)
    np.testing.assert_array_equal(nav.retract(free), free)
    # Goals a formation may place next to a box: inside its 0.5 m margin, outside the box.
    box = world.obstacles[3]
    near = np.asarray(box.center) + np.stack([np.full(50, 0.8 + rng.uniform(0.05, 0.45, 50).mean()),
                                              rng.uniform(-0.6, 0.6, 50), rng.uniform(-1.0, 1.0, 50)], 1)
    assert np.all(nav.clearance(near)[0].min(axis=1) < 0.0)
    moved = nav.retract(near)
    c, _ = nav.clearance(moved)
    assert np.all(c.min(axis=1) >= 0.05 - 1e-9)
    assert np.all(np.linalg.norm(moved - near, axis=1) < 0.6)
