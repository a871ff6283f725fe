"""One campaign run: a seed's draw flown in lockstep, reduced to the row ``runs.jsonl`` keeps.

``run_seed(job)`` is what the executor runs, in a local worker process or on a Dask worker:
it takes everything it needs in its argument (the resolved configuration, scenario included,
travels with the job), returns plain JSON data and touches no file, so any
``concurrent.futures.Executor`` can run it anywhere the package is installed.

The run flies on after an early (sequential) decision until the window's deadline
(``run_lockstep(stop_at_deadline=True)``), so that the recorded trajectory covers the whole
window the formation was designed for. From it ``flown_pmd_bound`` is the Chernoff bound of
eq. (3) on the trajectory actually flown: every tick of the window is a detector-slice with
exposure beta/loop_hz at the SNR (eq. 2c) of the vehicle's true distance from the true target,
against the bound of the static plan (``formation_pmd_bound``: the optimal formation held for
the deadline). Both at the paper's level alpha, the Neyman-Pearson test at the deadline; the
station's own sequential bound (``pmd_bound``) spends alpha/2 early and adds beta_e = 0.01.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs.campaign.draws import Draw
from gcs.config import DeploymentConfig
from gcs.core.detection import chernoff_bound, mu_of_distance
from gcs.lockstep import LockstepResult, run_lockstep

__all__ = ["ROW_VERSION", "RunJob", "flown_pmd_bound", "local_worker_init", "run_seed"]

ROW_VERSION = 1

_interruptible = False  # set in local worker processes (local_worker_init): Ctrl-C ends their run
_stop_seen = False  # a local worker saw Ctrl-C: the runs still queued for it end at once


@dataclass(frozen=True)
class RunJob:
    """What one run needs: the configuration, the seed's draw and the run's limits.

    Attributes
    ----------
    cfg : DeploymentConfig
        The resolved deployment (its scenario loaded).
    draw : Draw
        The seed's scenario draws (``gcs.campaign.draws``).
    max_time_s : float
        Simulated time (s) after which the run ends whatever the test says.
    takeoff_alt_m : float
        Take-off height (m) of the lockstep bring-up.
    """

    cfg: DeploymentConfig
    draw: Draw
    max_time_s: float
    takeoff_alt_m: float = 2.5


def local_worker_init() -> None:
    """Initializer of local worker processes: Ctrl-C stops the run in progress and those queued.

    A terminal's Ctrl-C reaches the whole process group; the campaign's own process cancels what
    it can, and a run in progress here ends at once (``KeyboardInterrupt``), as does every run
    the pool had already queued for this worker, instead of finishing for nothing. An idle
    worker only takes note: it stays up for the pool to shut down.
    """
    global _interruptible
    signal.signal(signal.SIGINT, _note_interrupt)
    _interruptible = True


def _note_interrupt(signum: int, frame: object) -> None:
    global _stop_seen
    _stop_seen = True


def _raise_interrupt(signum: int, frame: object) -> None:
    _note_interrupt(signum, frame)
    raise KeyboardInterrupt


def _finite(x: float | None) -> float | None:
    """``x`` as a JSON number: None for None and non-finite values (an infeasible threshold is inf)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) and abs(x) < 1e300 else None


def flown_pmd_bound(res: LockstepResult, cfg: DeploymentConfig) -> tuple[float | None, float]:
    """The PMD bound of eq. (3) on the trajectory flown over the window, and the time it covers (s).

    Each tick ``t`` in ``(start, start + deadline]`` contributes one slice per vehicle of exposure
    ``beta / loop_hz`` at the SNR of its true distance from the true target (``res.pos_enu``,
    ``res.target_enu``), with the vehicle's own cross-section. None when the window never opened;
    a run that ended before the deadline covers less than the deadline (the second value says).
    """
    if res.window_start_s is None or len(res.t) == 0:
        return None, 0.0
    det = cfg.detection
    dt = 1.0 / cfg.rates.loop_hz
    eps = 1e-9
    sel = (res.t > res.window_start_s + eps) & (res.t <= res.window_start_s + det.deadline_s + eps)
    if not sel.any():
        return 1.0, 0.0
    d = np.linalg.norm(res.pos_enu[sel] - res.target_enu[sel][:, None, :], axis=-1)  # (K, N)
    chi = np.asarray([v.cross_section_m2 for v in cfg.vehicles], dtype=float)
    mu = mu_of_distance(d, chi[None, :], det.beta_cps, det.a)  # type: ignore[arg-type]
    bound = chernoff_bound(mu, det.beta_cps * dt, det.alpha)
    return float(bound.pmd_bound), float(sel.sum() * dt)


def _run(job: RunJob) -> LockstepResult:
    d = job.draw
    return run_lockstep(
        job.cfg, hot=d.hot, seed=d.seed, max_time_s=job.max_time_s, takeoff_alt_m=job.takeoff_alt_m,
        stop_at_deadline=True, spawn_offsets_enu=np.asarray(d.spawn_offsets_enu, dtype=float),
        target_t0_s=d.target_t0_s, target_shift_enu=d.target_shift_enu, track_noise_m=d.track_noise_m,
        track_noise_seed=d.track_noise_seed)


def run_seed(job: RunJob) -> dict[str, Any]:
    """Fly ``job`` and return its ``runs.jsonl`` row (plain JSON data; module docstring).

    The row: ``seed``, ``hot``, ``draw`` (``Draw.to_json``), the decision (``decision``,
    ``decided_at_s`` since the window opened, ``statistic``, ``threshold``, ``pfa_bound``,
    ``pmd_bound``: the station's, frozen at its decision), ``flown_pmd_bound`` and
    ``flown_window_s``, ``formation_pmd_bound`` (the static plan), the safety minima
    (``min_inter_vehicle_m``, ``min_vehicle_target_m``), ``contacts``, ``deepest_contact_m``,
    where the target started (``target_start_enu``), when the window opened
    (``window_start_s``), ``sim_time_s``, ``wall_time_s`` and ``worker`` (host:pid).
    """
    wall0 = time.perf_counter()
    local = _interruptible and threading.current_thread() is threading.main_thread()
    if local:
        if _stop_seen:
            raise KeyboardInterrupt
        signal.signal(signal.SIGINT, _raise_interrupt)
    try:
        res = _run(job)
    finally:
        if local:
            signal.signal(signal.SIGINT, _note_interrupt)
    flown, covered = flown_pmd_bound(res, job.cfg)
    d = job.draw
    row = {
        "v": ROW_VERSION,
        "seed": d.seed,
        "hot": d.hot,
        "draw": d.to_json(),
        "decision": res.decision,
        "decided_at_s": _finite(res.decided_at_s),
        "statistic": _finite(res.statistic),
        "threshold": _finite(res.threshold),
        "pfa_bound": _finite(res.pfa_bound),
        "pmd_bound": _finite(res.pmd_bound),
        "flown_pmd_bound": _finite(flown),
        "flown_window_s": covered,
        "formation_pmd_bound": _finite(res.formation_pmd_bound),
        "min_inter_vehicle_m": _finite(res.min_inter_vehicle_m),
        "min_vehicle_target_m": _finite(res.min_vehicle_target_m),
        "contacts": int(res.contacts),
        "deepest_contact_m": float(res.deepest_contact_m),
        "target_start_enu": [float(x) for x in res.target_enu[0]] if len(res.target_enu) else None,
        "window_start_s": _finite(res.window_start_s),
        "sim_time_s": float(res.sim_time_s),
        "wall_time_s": time.perf_counter() - wall0,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    }
    # As runs.jsonl will hold it (lists, not tuples): the row in memory is the row on disk.
    return json.loads(json.dumps(row, allow_nan=False))
