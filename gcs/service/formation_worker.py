"""The formation QP (eq. 4) solved beside the 100 Hz loop instead of inside it.

At a handful of vehicles a warm formation update costs a fraction of a millisecond;
at 50 vehicles in an obstacle world it can cost more than the loop's 10 ms period
(OSQP iterating a QP that moves with the target; bench/bench_formation.py, figures
in docs/benchmarks.md). The formation does not have to be new every tick: the goals are the
target's *current* position plus the formation's offsets, and the offsets of any
feasible formation keep their separations (eq. 3d, 3e) wherever the target is, so
offsets a few ticks old still give goals d1 apart and d2 from the target. Only
their optimality lags, by the target's motion during one solve.

``FormationWorker`` runs ``FormationSolver.solve`` in a process of its own: the
loop submits the newest request (team, solver, target position) each tick without
waiting, and takes the newest finished result. Requests are never queued (a new
one replaces one not yet started), so a slow solve is skipped over, not
accumulated. A process, not a thread: the solver's Python between OSQP calls
holds the GIL, and every socket call of the loop (a hundred a tick at 50
vehicles) gives the GIL up and has to win it back, so a solving thread stretches
the 50-vehicle tick, most of all while the first 50-vehicle formation takes
seconds of solving. To leave the loop its core, the process runs at a
lower priority (nice 10: on a core the loop saturates it still gets about a tenth;
at nice 19 a 50-vehicle team can wait for its first formation for ever), rests after
each solve in proportion to the solve's duration (at most ``max_duty`` of the wall
time solving), and starts solves at least ``min_period_s`` apart (a formation a
tenth of a second old lags the target by a few centimetres; re-solving it every
tick buys nothing).

A solver goes to the worker process once, pickled as it was built (it must not
have solved in this process), or as a function that builds it there (building a
50-vehicle solver takes a fraction of a second, which the loop should not wait for); its warm
starts then live in the worker. Should
the process die, the request in flight is lost, a new process starts and the
next request carries the solvers again.

This is the I/O edge of the formation: a process, a thread and a clock, around
the pure solver. ``gcs serve`` uses it; lockstep runs solve inline, every tick,
so that they stay deterministic.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import pickle
import threading
import time
from collections.abc import Callable, Hashable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.core.formation import FormationSolver, SolvedFormation

__all__ = ["FormationWorker", "SolvedFormation"]

log = logging.getLogger(__name__)

# Spawn, not fork: the parent runs threads (links, Zenoh) that a forked child would
# inherit mid-flight.
_CONTEXT = mp.get_context("spawn")
_NICE = 10


def _solve_requests(conn: Connection) -> None:
    """The worker process: solve each request with its solver; answer (result, start, duration)."""
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # Background work: on a core shared with the loop, the scheduler serves the loop first.
    if hasattr(os, "nice"):
        os.nice(_NICE)
    solvers: dict[int, FormationSolver] = {}
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        if request is None:
            return
        token, blob, target, prev = request
        t0 = time.monotonic()
        if blob is not None:
            sent = pickle.loads(blob)
            try:
                solvers[token] = sent if isinstance(sent, FormationSolver) else sent()
            except Exception as exc:  # reported to the parent, which logs it
                conn.send((f"could not build the formation solver: {exc!r}", t0, 0.0))
                continue
        if token not in solvers:  # its build failed: the parent drops its requests
            conn.send(("the formation solver was never built", t0, 0.0))
            continue
        result = solvers[token].solve(target, prev)  # never raises (FormationSolver.solve)
        conn.send((result, t0, time.monotonic() - t0))


class FormationWorker:
    """A process that solves the newest formation request (see the module docstring).

    Parameters
    ----------
    max_duty : float
        Largest fraction of wall time spent solving, in (0, 1]; after a solve of d s the
        worker waits ``d (1/max_duty - 1)`` s before the next. The default leaves the loop
        three quarters of a core however long a solve takes (a solve of d s, then 3d s of rest).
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
        self._pending: tuple[Hashable, int, NDArray[np.float64], NDArray[np.float64] | None] | None = None
        self._done: SolvedFormation | None = None
        self._seq = 0
        self._closed = False
        self._idle = False  # waiting for a request (not solving, not resting)
        # Each solver once pickled, kept alive with its blob so that its id stays its token.
        self._solvers: dict[int, tuple[FormationSolver | Callable[[], FormationSolver], bytes]] = {}
        self._sent: set[int] = set()
        self._broken: set[int] = set()
        self._proc, self._conn = self._spawn()
        self._thread = threading.Thread(target=self._run, name="formation", daemon=True)
        self._thread.start()

    @staticmethod
    def _spawn() -> tuple[Any, Connection]:
        ours, theirs = _CONTEXT.Pipe()
        proc = _CONTEXT.Process(target=_solve_requests, args=(theirs,), name="radswarm-formation",
                                daemon=True)
        proc.start()
        theirs.close()
        return proc, ours

    def submit(self, key: Hashable, solver: FormationSolver | Callable[[], FormationSolver],
               target_pos_enu: NDArray[np.float64],
               prev_positions: NDArray[np.float64] | None = None) -> None:
        """Ask for ``solver.solve(target_pos_enu, prev_positions)`` in the worker.

        Replaces a request not yet started. Never blocks (but the first request with a solver
        pickles it).

        ``solver`` is a solver, or a picklable function without arguments that builds one
        (e.g. a ``functools.partial`` of ``FormationSolver``): then it is built in the worker,
        once. A function that fails there is logged and its requests are dropped.

        Raises
        ------
        TypeError
            For a solver that has already solved in this process (it cannot be pickled).
        """
        prev = None if prev_positions is None else np.array(prev_positions, dtype=float)
        token = id(solver)
        with self._cond:
            if token in self._broken:
                return
            if token not in self._solvers:
                try:
                    blob = pickle.dumps(solver)
                except (TypeError, pickle.PicklingError) as exc:
                    raise TypeError("a FormationSolver that has solved in this process cannot move to "
                                    f"the worker: {exc}") from exc
                self._solvers[token] = (solver, blob)
            self._pending = (key, token, np.array(target_pos_enu, dtype=float), prev)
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

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the worker; a solve in progress is abandoned (the process is ended)."""
        with self._cond:
            self._closed = True
            idle = self._idle  # then the thread is not using the pipe, and will not again
            self._cond.notify()
        if idle:
            with contextlib.suppress(OSError):
                self._conn.send(None)
            self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout_s)
        self._thread.join(timeout_s)
        self._conn.close()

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
                key, token, target, prev = self._pending  # type: ignore[misc]
                self._pending = None
                blob = None if token in self._sent else self._solvers[token][1]
            try:
                self._conn.send((token, blob, target, prev))
                result, started, took = self._conn.recv()
            except (EOFError, OSError) as exc:
                with self._cond:
                    if self._closed:
                        return
                    log.error("formation worker process ended (%s); starting a new one", exc)
                    self._conn.close()
                    self._proc, self._conn = self._spawn()
                    self._sent.clear()
                continue
            self._sent.add(token)
            if isinstance(result, str):
                with self._cond:
                    self._broken.add(token)  # before the log line: a submit after it is dropped
                log.error("formation worker: %s; its requests are dropped", result)
                continue
            with self._cond:
                self._seq += 1
                self._done = SolvedFormation(key=key, result=result, target_pos_enu=target, seq=self._seq,
                                             started_s=started)
                rest = max(took * self._rest, self._min_period_s - took)
                if rest > 0.0 and not self._closed:
                    self._cond.wait_for(lambda: self._closed, timeout=rest)
