"""The formation QP (eq. 4) solved beside the 100 Hz loop instead of inside it.

At a handful of vehicles a warm formation update costs a fraction of a millisecond;
at 50 vehicles in an obstacle world it costs tens of milliseconds (OSQP iterating a
QP that moves with the target; bench/bench_formation.py), more than the loop's
10 ms period. The formation does not have to be new every tick: the goals are the
target's *current* position plus the formation's offsets, and the offsets of any
feasible formation keep their separations (eq. 3d, 3e) wherever the target is, so
offsets a few ticks old still give goals d1 apart and d2 from the target. Only
their optimality lags, by the target's motion during one solve.

``FormationWorker`` runs ``FormationSolver.solve`` on a thread of its own: the
loop submits the newest request (team, solver, target position) each tick without
waiting, and takes the newest finished result. Requests are never queued (a new
one replaces one not yet started), so a slow solve is skipped over, not
accumulated. OSQP releases the GIL while it iterates, so the loop keeps its
rhythm; to leave the loop its core, the worker rests after each solve in
proportion to the solve's duration (at most ``max_duty`` of the wall time solving),
and starts solves at least ``min_period_s`` apart (a formation a tenth of a second
old lags the target by a few centimetres; re-solving it every tick buys nothing).

This is the I/O edge of the formation: a thread and a clock, around the pure
solver. ``gcs serve`` uses it; lockstep runs solve inline, every tick, so that
they stay deterministic.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs.formation import FormationResult, FormationSolver

__all__ = ["FormationWorker", "SolvedFormation"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SolvedFormation:
    """A finished request: the result and the target position (ENU, m) it was solved for."""

    key: Hashable
    result: FormationResult
    target_pos_enu: NDArray[np.float64]
    seq: int


class FormationWorker:
    """A thread that solves the newest formation request (see the module docstring).

    Parameters
    ----------
    max_duty : float
        Largest fraction of wall time spent solving, in (0, 1]; after a solve of d s the
        worker waits ``d (1/max_duty - 1)`` s before the next. The default leaves the loop
        three quarters of a core at 50 vehicles (~50 ms a solve: one every 0.2 s).
    min_period_s : float
        Shortest time from the start of one solve to the start of the next, s (>= 0); the
        default re-solves a small team's formation at 10 Hz.
    """

    def __init__(self, max_duty: float = 0.25, min_period_s: float = 0.1) -> None:
        if not (0.0 < max_duty <= 1.0):
            raise ValueError(f"max_duty must be in (0, 1], got {max_duty!r}")
        if not (min_period_s >= 0.0):
            raise ValueError(f"min_period_s must be >= 0, got {min_period_s!r}")
        self._rest = 1.0 / max_duty - 1.0
        self._min_period_s = float(min_period_s)
        self._cond = threading.Condition()
        self._pending: tuple[Hashable, FormationSolver, NDArray[np.float64], NDArray[np.float64] | None] \
            | None = None
        self._done: SolvedFormation | None = None
        self._seq = 0
        self._closed = False
        self._idle = False  # waiting for a request (not solving, not resting)
        self._thread = threading.Thread(target=self._run, name="formation", daemon=True)
        self._thread.start()

    def submit(self, key: Hashable, solver: FormationSolver, target_pos_enu: NDArray[np.float64],
               prev_positions: NDArray[np.float64] | None = None) -> None:
        """Ask for ``solver.solve(target_pos_enu, prev_positions)``; replaces a request not yet
        started. Never blocks."""
        prev = None if prev_positions is None else np.array(prev_positions, dtype=float)
        with self._cond:
            self._pending = (key, solver, np.array(target_pos_enu, dtype=float), prev)
            # Wake the thread only if it waits for work: a resting one would wake up, find
            # its rest unfinished and sleep again, a GIL hand-over per tick for nothing.
            if self._idle:
                self._cond.notify()

    def cancel(self) -> None:
        """Drop the request not yet started, if any (a team change makes it moot)."""
        with self._cond:
            self._pending = None

    def latest(self, key: Hashable) -> SolvedFormation | None:
        """The newest finished solve for ``key``, or None."""
        with self._cond:
            done = self._done
        return done if done is not None and done.key == key else None

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the thread after the solve in progress, if any (a first formation of 50 vehicles
        takes seconds; a process that exits during a solve is aborted by the solver's runtime)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("formation worker still solving after %.0f s; leaving it", timeout_s)

    def __enter__(self) -> FormationWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._idle = True
                while self._pending is None and not self._closed:
                    self._cond.wait()
                self._idle = False
                if self._closed:
                    return
                key, solver, target, prev = self._pending  # type: ignore[misc]
                self._pending = None
            t0 = time.monotonic()
            result = solver.solve(target, prev)  # never raises (FormationSolver.solve)
            took = time.monotonic() - t0
            with self._cond:
                self._seq += 1
                self._done = SolvedFormation(key=key, result=result, target_pos_enu=target, seq=self._seq)
                rest = max(took * self._rest, self._min_period_s - took)
                if rest > 0.0 and not self._closed:
                    self._cond.wait_for(lambda: self._closed, timeout=rest)
