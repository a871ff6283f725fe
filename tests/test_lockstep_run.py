"""gcs/lockstep.py: the ground station flying the SITL on one simulated clock (no sockets).

The same loop body as ``gcs serve`` (``GroundStation``), so these runs check the flying itself:
the separations of eq. (3d)(3e) and obstacle contacts for teams larger than the default, and
that a run is a pure function of its seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import msgspec
import numpy as np
import pytest

from gcs.config import DeploymentConfig, load_config, parse_config
from gcs.core.station import GroundStation, StationStep
from gcs.lockstep import LockstepResult, run_lockstep

ROOT = Path(__file__).resolve().parent.parent


def _team(n: int) -> DeploymentConfig:
    """configs/sim.toml with n vehicles (the links are never opened in lockstep)."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    head, rest = text[:text.index("[[vehicles]]")], text[text.index("[detection]"):]
    vehicles = "".join(f'[[vehicles]]\nsysid = {k + 1}\nendpoint = "udpin:127.0.0.1:{20000 + k}"\n\n'
                       for k in range(n))
    return parse_config(head + vehicles + rest, where=f"<sim.toml with {n} vehicles>")


@pytest.mark.timeout(240)
@pytest.mark.parametrize("n", [3, 6, 10])
def test_a_team_in_formation_keeps_d1_d2_and_touches_nothing(n: int) -> None:
    cfg = _team(n)
    assert cfg.sysids == list(range(1, n + 1))
    res = run_lockstep(cfg, hot=True, seed=0, max_time_s=600.0, stop_at_decision=False, max_ticks=1200)
    assert res.contacts == 0 and res.deepest_contact_m == 0.0
    assert res.min_inter_vehicle_m >= cfg.safety.d1_m
    assert res.min_vehicle_target_m >= cfg.safety.d2_m


@pytest.mark.timeout(120)
def test_the_active_set_formation_qp_flies_the_paper_mission_the_same() -> None:
    # planner.formation_qp = "active-set" (gcs.core.formation, "Two QP methods"): the same
    # separations and decision as OSQP's formation, at the same PMD bound within 1 %.
    cfg = load_config(ROOT / "configs" / "sim.toml")
    planner = msgspec.structs.replace(cfg.planner, formation_qp="active-set")
    fast = msgspec.structs.replace(cfg, planner=planner)
    a = run_lockstep(fast, hot=True, seed=0, max_time_s=90.0)
    b = run_lockstep(cfg, hot=True, seed=0, max_time_s=90.0)
    assert a.decision == b.decision == "radioactive"
    assert a.contacts == 0 and a.min_inter_vehicle_m >= cfg.safety.d1_m
    assert a.min_vehicle_target_m >= cfg.safety.d2_m
    assert a.formation_pmd_bound == pytest.approx(b.formation_pmd_bound, rel=0.01)


def _in_team(res: LockstepResult, takeoff_alt_m: float = 2.5) -> slice:
    """The ticks from the first one at which every vehicle has reached the take-off height (the
    lockstep bring-up's rule for joining the team) to the end."""
    up = np.all(res.pos_enu[:, :, 2] > takeoff_alt_m - 0.1, axis=1)
    assert up.any(), "the team never formed"
    return slice(int(np.argmax(up)), None)


@pytest.mark.timeout(300)
def test_a_crowd_of_30_converging_keeps_d1_d2_and_the_altitude_floor() -> None:
    # Thirty vehicles from the 1.6 m spawn grid, converging on the target together: the crowd in
    # which the safety rows were jointly infeasible (a vehicle blocked ahead was asked to flee the
    # ones behind at their speed), pairs closed to 1.31 m and vehicles flew at 0.19 m, below
    # safety.min_altitude_m, pressed onto the navigation function's floor by their neighbours.
    cfg = _team(30)
    res = run_lockstep(cfg, hot=True, seed=0, max_time_s=600.0, stop_at_decision=False, max_ticks=1100)
    team = _in_team(res)
    pos = res.pos_enu[team]
    dist = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    iu = np.triu_indices(pos.shape[1], 1)
    assert res.contacts == 0 and res.deepest_contact_m == 0.0
    assert dist[:, iu[0], iu[1]].min() >= cfg.safety.d1_m
    assert np.linalg.norm(pos - res.target_enu[team][:, None], axis=-1).min() >= cfg.safety.d2_m
    assert pos[:, :, 2].min() >= cfg.safety.min_altitude_m


class _Recording(GroundStation):
    """The station, keeping each tick's goals (what it does is unchanged)."""

    def __init__(self, cfg: DeploymentConfig) -> None:
        super().__init__(cfg.station)
        self.goals: list[tuple[float, np.ndarray]] = []

    def step(self, t: float, dt: float, streaming: Sequence[int], active: Sequence[int]) -> StationStep:
        out = super().step(t, dt, streaming, active)
        if len(out.goals) == len(self.cfg.sysids):
            self.goals.append((t, np.array([out.goals[s] for s in self.cfg.sysids])))
        return out


@pytest.mark.timeout(240)
def test_the_paper_scenario_decides_in_lockstep_and_is_repeatable() -> None:
    cfg = load_config(ROOT / "configs" / "sim.toml")
    station = _Recording(cfg)
    res = run_lockstep(cfg, hot=True, seed=3, max_time_s=120.0, station=station)
    assert res.decision in ("radioactive", "not_radioactive", "inconclusive")
    assert res.decided_at_s is not None and res.decided_at_s <= cfg.detection.deadline_s
    assert res.contacts == 0
    assert res.min_inter_vehicle_m >= cfg.safety.d1_m and res.min_vehicle_target_m >= cfg.safety.d2_m
    # The window opened once the team held the formation it earned (10 s of formation flight
    # after its first tick at the least), at margins far below the 0.15 m cap, with every member
    # within 0.2 m of its goal for the second before (holding the formation through the window:
    # bench/bench_formation_quality.py, docs/benchmarks.md "Formation quality").
    t = np.array([g[0] for g in station.goals])
    assert res.window_start_s is not None and res.window_start_s > t[0] + 10.0
    goals = np.array([g[1] for g in station.goals])
    pos = res.pos_enu[np.searchsorted(res.t, t)]
    worst = np.linalg.norm(pos - goals, axis=-1).max(axis=1)
    before = worst[(t >= res.window_start_s - 1.0) & (t < res.window_start_s)]
    assert before.size >= 99 and before.max() < 0.2
    m1, m2 = station._design
    assert m2 <= 0.05 and m1 <= 0.13
    again = run_lockstep(cfg, hot=True, seed=3, max_time_s=120.0, max_ticks=len(res.t))
    np.testing.assert_array_equal(again.pos_enu, res.pos_enu)
    assert (again.decision, again.decided_at_s) == (res.decision, res.decided_at_s)
