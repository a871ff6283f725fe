"""gcs/service/formation_worker.py: the formation solved on its own thread, and the station using it.

Real solvers on a real thread; every wait is on a condition with a timeout.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for

from gcs.config import DeploymentConfig, load_config
from gcs.core.detection import DetectionModel
from gcs.core.formation import FormationSolver
from gcs.core.station import GroundStation
from gcs.service.formation_worker import FormationWorker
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
    # After a solve the worker rests 99 times as long: time to submit and cancel before it looks.
    with FormationWorker(max_duty=0.01) as worker:
        worker.submit("a", solver, np.zeros(3))
        # The worker rests a multiple of each solve's time before the next: generous on a loaded machine.
        first = wait_for(lambda: worker.latest("a"), 60.0)
        worker.submit("b", solver, np.ones(3))
        worker.cancel()
        worker.submit("c", solver, np.ones(3))
        last = wait_for(lambda: worker.latest("c"), 60.0)
        assert last.seq == first.seq + 1   # "b" was never solved


def test_max_duty_is_validated() -> None:
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="max_duty"):
            FormationWorker(max_duty=bad)


def test_solves_start_at_least_min_period_apart() -> None:
    solver = _solver()
    seen: dict[int, float] = {}
    with FormationWorker(max_duty=1.0, min_period_s=0.05) as worker:
        k = 0

        def six_solves() -> bool:
            nonlocal k
            k += 1
            worker.submit("team", solver, np.array([0.01 * k, 0.0, 0.0]))  # a request every poll
            if (d := worker.latest("team")) is not None:
                seen[d.seq] = d.started_s
            return len(seen) >= 6

        assert wait_for(six_solves, 20.0, interval=0.005)
    # A warm 3-vehicle solve takes about a millisecond: without the period they would follow
    # each other almost at once.
    gaps = [seen[q + 1] - seen[q] for q in seen if q + 1 in seen]
    assert gaps and min(gaps) >= 0.05 - 1e-3
    with pytest.raises(ValueError, match="min_period_s"):
        FormationWorker(min_period_s=-1.0)


def test_a_solver_used_here_is_refused_and_a_dead_process_is_replaced() -> None:
    used = _solver()
    used.solve(np.zeros(3))
    solver = _solver()
    with FormationWorker() as worker:
        with pytest.raises(TypeError, match="has solved in this process"):
            worker.submit("team", used, np.zeros(3))
        worker.submit("team", solver, np.zeros(3))
        first = wait_for(lambda: worker.latest("team"), 20.0)
        # A fault that cannot be produced through the API: the worker process killed.
        worker._proc.kill()
        worker._proc.join(5.0)

        def solved_again() -> object:
            worker.submit("team", solver, np.array([0.5, 0.0, 0.0]))
            d = worker.latest("team")
            return d is not None and d.seq > first.seq and d.target_pos_enu[0] == 0.5

        assert wait_for(solved_again, 30.0, interval=0.05)
        assert worker._proc.is_alive()


def test_a_solver_built_in_the_worker_solves_as_one_built_here_and_a_failing_build_is_dropped(
        caplog: pytest.LogCaptureFixture) -> None:
    here = _solver().solve(np.array([1.0, 2.0, 0.0]))
    # The worker rests a multiple of each solve's time before the next (it shares the CPU with the
    # loop), so on a loaded machine a request can wait tens of seconds: the waits are generous.
    with FormationWorker() as worker:
        worker.submit("built there", functools.partial(_solver, 3), np.array([1.0, 2.0, 0.0]))
        there = wait_for(lambda: worker.latest("built there"), 60.0)
        np.testing.assert_allclose(there.result.offsets, here.offsets, atol=1e-9)
        assert there.result.pmd_bound == pytest.approx(here.pmd_bound, rel=1e-9)
        # No vehicles is refused by FormationSolver: the worker says so and drops the requests.
        bad = functools.partial(FormationSolver, 0, 1.5, 0.5, 0.5, DetectionModel(), 50.0)
        with caplog.at_level(logging.ERROR, logger="gcs.service.formation_worker"):
            worker.submit("bad", bad, np.zeros(3))
            assert wait_for(lambda: "could not build the formation solver" in caplog.text, 60.0)
        worker.submit("bad", bad, np.zeros(3))
        worker.submit("built there", functools.partial(_solver, 3), np.array([1.5, 2.0, 0.0]))
        assert wait_for(lambda: (d := worker.latest("built there")) is not None
                        and d.target_pos_enu[0] == 1.5, 60.0)
        assert worker.latest("bad") is None
        assert caplog.text.count("could not build") == 1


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
        threaded = GroundStation(cfg.station, formation_worker=worker)
        inline = GroundStation(cfg.station)
        t = 0.0
        # In the open: beside a box the restricted QP has several local optima, and a worker's 10 Hz
        # path and the inline 100 Hz one may settle in different ones.
        target = np.array([-2.0, 0.0, 0.0])
        _feed(threaded, t, pos, target, vel)
        step = threaded.step(t, DT, cfg.sysids, cfg.sysids)
        # The team's first formation is solved on the worker; meanwhile everyone holds.
        assert step.formation.status == "re-planning" and step.formation.goals_enu == []
        for s in cfg.sysids:
            np.testing.assert_allclose(step.setpoints[s].pos_enu, pos[s])

        def arrived() -> bool:
            _feed(threaded, t, pos, target, vel)
            return len(threaded.step(t, DT, cfg.sysids, cfg.sysids).formation.goals_enu) == 3

        wait_for(arrived, 10.0)
        for k in range(60):
            # The track is consistent (its positions advance by its velocity): the station places
            # the goals on its estimate of the target (planner.target_filter_s), which is then the
            # target itself.
            t += DT
            target = target + vel * DT
            for gs in (threaded, inline):
                _feed(gs, t, pos, target, vel)
            step = threaded.step(t, DT, cfg.sysids, cfg.sysids)
            inline.step(t, DT, cfg.sysids, cfg.sysids)
            goals = np.asarray(step.formation.goals_enu)
            assert len(goals) == 3, k
            assert np.linalg.norm(goals - target, axis=1).min() >= d2 - 1e-6
            pair = np.linalg.norm(goals[:, None] - goals[None], axis=-1)[np.triu_indices(3, 1)]
            assert pair.min() >= d1 - 1e-6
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


def test_station_with_a_worker_keeps_the_survivors_places_until_the_new_team_is_planned(
        cfg: DeploymentConfig) -> None:
    pos = {s: np.array([*cfg.scenario.spawns[k][:2], 2.5]) for k, s in enumerate(cfg.sysids)}
    target = np.array([5.0, -3.0, 0.0])
    d1 = cfg.safety.formation_d1_m
    with FormationWorker() as worker:
        gs = GroundStation(cfg.station, formation_worker=worker)
        t = 0.0

        def planned(team: list[int]) -> object:
            _feed(gs, t, pos, target, np.zeros(3))
            step = gs.step(t, DT, [1, 2, 3], team)
            return step if step.formation.status != "re-planning" else None

        before = wait_for(lambda: planned([1, 2, 3]), 10.0)
        old = dict(zip(before.formation.sysids, before.formation.goals_enu, strict=True))
        _feed(gs, t, pos, target, np.zeros(3))
        step = gs.step(t, DT, [1, 2, 3], [1, 2])   # vehicle 3 lost
        assert step.formation.sysids == [1, 2] and set(step.setpoints) == {1, 2, 3}
        if step.formation.status == "re-planning":   # 1 and 2 keep their places meanwhile
            assert dict(zip([1, 2], step.formation.goals_enu, strict=True)) == {s: old[s] for s in (1, 2)}
        after = wait_for(lambda: planned([1, 2]), 10.0)
        goals = np.asarray(after.formation.goals_enu)
        assert after.formation.sysids == [1, 2] and np.linalg.norm(goals[0] - goals[1]) >= d1 - 1e-6
        # vehicle 3, streaming but out of the team, holds where it was
        np.testing.assert_allclose(after.setpoints[3].pos_enu, pos[3])
