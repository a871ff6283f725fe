"""gcs/formation_worker.py: the formation solved on its own thread, and the station using it.

Real solvers on a real thread; every wait is on a condition with a timeout.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for

from gcs.config import DeploymentConfig, load_config
from gcs.detection import DetectionModel
from gcs.formation import FormationSolver
from gcs.formation_worker import FormationWorker
from gcs.station import GroundStation
from protocol.topics import TargetTrack

ROOT = Path(__file__).resolve().parent.parent
DT = 0.01


@pytest.fixture(scope="module")
def cfg() -> DeploymentConfig:
    return load_config(ROOT / "configs" / "sim.toml")


def _solver(n: int = 3) -> FormationSolver:
    return FormationSolver(n, 1.5, 0.5, 0.5, DetectionModel(), 50.0)


def test_the_newest_request_replaces_one_not_started_and_its_result_arrives() -> None:
    solver = _solver()
    with FormationWorker() as worker:
        for k in range(200):
            worker.submit("team", solver, np.array([0.01 * k, 0.0, 0.0]))
        assert wait_for(lambda: (d := worker.latest("team")) is not None
                        and d.target_pos_enu[0] == pytest.approx(1.99), 10.0)
        done = worker.latest("team")
        assert done is not None
        # replaced requests were skipped, not queued: far fewer solves than submissions
        assert done.seq < 200
        assert not done.result.fallback
        np.testing.assert_allclose(done.result.positions_enu, done.target_pos_enu + done.result.offsets)
        assert worker.latest("another team") is None


def test_cancel_drops_the_request_not_yet_started() -> None:
    solver = _solver()
    with FormationWorker(max_duty=1.0) as worker:
        with worker.solver_lock:  # the worker cannot start while the lock is held elsewhere...
            worker.submit("a", solver, np.zeros(3))
            assert wait_for(lambda: worker._pending is None, 5.0)  # ...but it has taken the request
            worker.submit("b", solver, np.ones(3))
            worker.cancel()
        assert wait_for(lambda: worker.latest("a") is not None, 5.0)
        assert worker.latest("b") is None and worker._pending is None


def test_max_duty_is_validated() -> None:
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="max_duty"):
            FormationWorker(max_duty=bad)


def _feed(gs: GroundStation, t: float, pos: dict[int, np.ndarray], target: np.ndarray,
          target_vel: np.ndarray) -> None:
    gs.observe_target(TargetTrack(t=t, pos_enu=tuple(target), vel_enu=tuple(target_vel)))
    for s, p in pos.items():
        gs.observe_vehicle(s, t, p, (0.0, 0.0, 0.0))


def test_station_with_a_worker_keeps_separations_and_converges_to_the_inline_formation(
        cfg: DeploymentConfig) -> None:
    pos = {s: np.array([*cfg.scenario.spawns[k][:2], 2.5]) for k, s in enumerate(cfg.sysids)}
    d1, d2 = cfg.safety.formation_d1_m, cfg.safety.formation_d2_m
    vel = np.array([1.5, 0.0, 0.0])
    with FormationWorker() as worker:
        threaded = GroundStation(cfg, formation_worker=worker)
        inline = GroundStation(cfg)
        t = 0.0
        target = np.array([-2.0, -3.0, 0.0])
        for k in range(60):
            target = target + vel * DT
            for gs in (threaded, inline):
                _feed(gs, t, pos, target, vel)
            step = threaded.step(t, DT, cfg.sysids, cfg.sysids)
            inline.step(t, DT, cfg.sysids, cfg.sysids)
            goals = np.asarray(step.formation.goals_enu)
            # the first tick of a team is solved in that tick, even with a worker
            assert len(goals) == 3, k
            assert np.linalg.norm(goals - target, axis=1).min() >= d2 - 1e-6
            pair = np.linalg.norm(goals[:, None] - goals[None], axis=-1)[np.triu_indices(3, 1)]
            assert pair.min() >= d1 - 1e-6
            t += DT
        # Target at rest: the worker's formation catches up with the inline one.
        def goals(step: object) -> list[tuple[float, ...]]:
            return sorted(map(tuple, step.formation.goals_enu))  # type: ignore[attr-defined]

        for _ in range(400):
            for gs in (threaded, inline):
                _feed(gs, t, pos, target, np.zeros(3))
            a = threaded.step(t, DT, cfg.sysids, cfg.sysids)
            b = inline.step(t, DT, cfg.sysids, cfg.sysids)
            t += DT
            if np.allclose(goals(a), goals(b), atol=1e-3):
                break
        np.testing.assert_allclose(goals(a), goals(b), atol=1e-3)
        assert a.formation.pmd_bound == pytest.approx(b.formation.pmd_bound, rel=1e-2)


def test_station_with_a_worker_replans_a_lost_vehicle_in_the_same_tick(cfg: DeploymentConfig) -> None:
    pos = {s: np.array([*cfg.scenario.spawns[k][:2], 2.5]) for k, s in enumerate(cfg.sysids)}
    target = np.array([5.0, -3.0, 0.0])
    with FormationWorker() as worker:
        gs = GroundStation(cfg, formation_worker=worker)
        t = 0.0
        for _ in range(5):
            _feed(gs, t, pos, target, np.zeros(3))
            gs.step(t, DT, [1, 2, 3], [1, 2, 3])
            t += DT
        _feed(gs, t, pos, target, np.zeros(3))
        step = gs.step(t, DT, [1, 2], [1, 2])
        assert step.formation.sysids == [1, 2] and len(step.formation.goals_enu) == 2
        goals = np.asarray(step.formation.goals_enu)
        assert np.linalg.norm(goals[0] - goals[1]) >= cfg.safety.formation_d1_m - 1e-6
        # later ticks take the worker's solves for the new team
        key = (gs._team_gen, (1, 2))

        def worker_solved() -> object:
            assert gs.step(t, DT, [1, 2], [1, 2]).formation.sysids == [1, 2]
            return worker.latest(key)

        assert wait_for(worker_solved, 5.0)
