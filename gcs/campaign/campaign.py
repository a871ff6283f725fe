"""A Monte-Carlo campaign: lockstep runs over seeds through any ``concurrent.futures.Executor``.

``run_campaign(spec, out_dir, executor)`` opens (or resumes) the campaign directory
(``gcs.campaign.store``), makes each seed's draw (``gcs.campaign.draws``), submits one
``gcs.campaign.runner.run_seed`` job per seed not yet in ``runs.jsonl`` and appends each row as
its run finishes, in the order they finish. It knows the executor only through ``submit`` and
the futures it returns, so a local ``ProcessPoolExecutor`` and a Dask cluster
(``distributed.Client(...).get_executor()``) run it alike (``gcs.campaign.executors``).

A run that raises is reported (``CampaignOutcome.failed``) and leaves no row, so the next
``gcs campaign`` on the directory tries it again. ``KeyboardInterrupt`` (Ctrl-C) cancels the
runs not started yet, lets those the executor has already handed to a worker finish (their rows
are written too; a run that Ctrl-C reached in its worker leaves none) and returns with
``interrupted`` set: every finished row is in the file. A second Ctrl-C while those finish
propagates, for the caller to abandon them.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.campaign.draws import Draw, DrawParams, draw
from gcs.campaign.runner import RunJob, run_seed
from gcs.campaign.store import RUNS_FILE, CampaignIdentity, RunsFile, config_hash, open_campaign
from gcs.config import DeploymentConfig
from gcs.lockstep import base_spawns
from protocol.world import MIN_SPAWN_SEPARATION_M

__all__ = ["CampaignOutcome", "CampaignSpec", "ProgressEvent", "Tally", "make_draws", "run_campaign"]

log = logging.getLogger(__name__)

_DEFAULT_EXTRA_TIME_S = 60.0  # beyond the deadline: the climb, a slow formation, the grace


@dataclass(frozen=True)
class CampaignSpec:
    """What to run: a configuration, the seeds, the hot fraction and the draws' spreads.

    ``max_time_s`` None: the deadline plus 60 s of simulated time. Raises ``ValueError`` naming
    the option for runs < 1, a negative first seed, a hot fraction outside [0, 1] or a time
    limit that is not positive.
    """

    cfg: DeploymentConfig
    runs: int
    first_seed: int = 0
    hot_fraction: float = 0.5
    draw_params: DrawParams = field(default_factory=DrawParams)
    max_time_s: float | None = None
    takeoff_alt_m: float = 2.5

    def __post_init__(self) -> None:
        if not (isinstance(self.runs, int) and self.runs >= 1):
            raise ValueError(f"--runs must be at least 1, got {self.runs!r}")
        if not (isinstance(self.first_seed, int) and self.first_seed >= 0):
            raise ValueError(f"--first-seed must be an integer >= 0, got {self.first_seed!r}")
        f = self.hot_fraction
        if not (isinstance(f, int | float) and math.isfinite(f) and 0.0 <= f <= 1.0):
            raise ValueError(f"--hot-fraction must be in [0, 1], got {f!r}")
        if self.max_time_s is not None and not (math.isfinite(self.max_time_s) and self.max_time_s > 0):
            raise ValueError(f"--max-time must be a positive number of seconds, got {self.max_time_s!r}")
        if not (math.isfinite(self.takeoff_alt_m) and self.takeoff_alt_m > 0):
            raise ValueError(f"takeoff_alt_m must be > 0, got {self.takeoff_alt_m!r}")

    @property
    def time_limit_s(self) -> float:
        """Simulated time (s) after which a run ends."""
        if self.max_time_s is not None:
            return float(self.max_time_s)
        return self.cfg.detection.deadline_s + _DEFAULT_EXTRA_TIME_S

    @property
    def seeds(self) -> range:
        """The campaign's seeds, ``first_seed`` .. ``first_seed + runs - 1``."""
        return range(self.first_seed, self.first_seed + self.runs)

    def identity(self) -> CampaignIdentity:
        """What ``campaign.json`` must match to resume (``gcs.campaign.store``)."""
        return CampaignIdentity(config_hash=config_hash(self.cfg), hot_fraction=float(self.hot_fraction),
                                draw_params=self.draw_params, max_time_s=self.time_limit_s,
                                takeoff_alt_m=float(self.takeoff_alt_m))


def make_draws(spec: CampaignSpec, seeds: Iterable[int]) -> list[Draw]:
    """The draws of ``seeds`` for ``spec``: spawns kept apart by more than d1 plus the tracking margin."""
    cfg = spec.cfg
    base = base_spawns(cfg)
    min_sep = max(cfg.safety.formation_d1_m, MIN_SPAWN_SEPARATION_M)
    return [draw(s, hot_fraction=spec.hot_fraction, base_spawns_enu=base, scenario=cfg.scenario,
                 min_separation_m=min_sep, params=spec.draw_params) for s in seeds]


@dataclass
class Tally:
    """Counts over the campaign's rows so far: hot detections, cold false alarms, failures."""

    total: int
    done: int = 0
    hot: int = 0
    detected: int = 0
    cold: int = 0
    false_alarms: int = 0
    failed: int = 0

    def add(self, row: Mapping[str, Any]) -> None:
        """Count one finished run's row."""
        self.done += 1
        radioactive = row.get("decision") == "radioactive"
        if row.get("hot"):
            self.hot += 1
            self.detected += radioactive
        else:
            self.cold += 1
            self.false_alarms += radioactive

    @property
    def p_detect(self) -> float | None:
        """Hot runs decided radioactive, as a fraction; None before any hot run."""
        return self.detected / self.hot if self.hot else None


@dataclass(frozen=True)
class ProgressEvent:
    """One run finished (``row``) or failed (``error``), and where the campaign stands."""

    seed: int
    row: Mapping[str, Any] | None
    error: str | None
    tally: Tally
    elapsed_s: float
    eta_s: float | None


@dataclass(frozen=True)
class CampaignOutcome:
    """How a ``run_campaign`` call ended.

    ``rows`` are all the campaign's rows of the requested seeds (resumed ones included), by
    seed; ``new`` how many this call ran, ``skipped`` how many were there already; ``failed``
    maps seeds to their error; ``interrupted``: Ctrl-C stopped it.
    """

    rows: list[dict[str, Any]]
    new: int
    skipped: int
    failed: dict[int, str]
    interrupted: bool
    wall_time_s: float
    runs_path: Path


def run_campaign(spec: CampaignSpec, out_dir: str | Path, executor: cf.Executor, *,
                 on_progress: Callable[[ProgressEvent], None] | None = None,
                 on_start: Callable[[int, int], None] | None = None,
                 on_interrupt: Callable[[int], None] | None = None) -> CampaignOutcome:
    """Run ``spec``'s seeds not yet in ``out_dir`` on ``executor`` (module docstring).

    ``on_start(todo, skipped)`` is called once the seeds to run are known, ``on_progress`` after
    every finished or failed run, ``on_interrupt(running)`` at Ctrl-C with the number of runs
    that finish before it returns. Raises ``gcs.campaign.store.CampaignError`` for a directory
    of another campaign, ``ValueError`` for draws the scenario cannot hold, and
    ``KeyboardInterrupt`` for a second Ctrl-C.
    """
    out = Path(out_dir)
    cfg = spec.cfg
    summary = {"vehicles": len(cfg.vehicles), "d1_m": cfg.safety.d1_m, "d2_m": cfg.safety.d2_m,
               "deadline_s": cfg.detection.deadline_s, "alpha": cfg.detection.alpha,
               "sequential": cfg.detection.sequential, "rule": cfg.detection.decision_rule,
               "exact_rho": cfg.detection.exact_rho if cfg.detection.decision_rule == "exact" else None,
               "scenario": cfg.scenario.name}
    rows_before = open_campaign(out, spec.identity(), source=cfg.source, runs=spec.runs,
                                first_seed=spec.first_seed, config=summary)
    wanted = set(spec.seeds)
    have = {int(r["seed"]): r for r in rows_before if int(r["seed"]) in wanted}
    todo = [s for s in spec.seeds if s not in have]
    tally = Tally(total=spec.runs)
    for r in have.values():
        tally.add(r)
    if on_start is not None:
        on_start(len(todo), len(have))
    jobs = [RunJob(cfg=spec.cfg, draw=d, max_time_s=spec.time_limit_s, takeoff_alt_m=spec.takeoff_alt_m)
            for d in make_draws(spec, todo)]
    failed: dict[int, str] = {}
    new: dict[int, dict[str, Any]] = {}
    interrupted = False
    t0 = time.monotonic()
    runs_file = RunsFile(out / RUNS_FILE)
    futures: dict[cf.Future[dict[str, Any]], int] = {}

    def take(fut: cf.Future[dict[str, Any]], stopping: bool) -> None:
        seed = futures[fut]
        error = None
        row: dict[str, Any] | None = None
        try:
            row = fut.result()
        except cf.CancelledError:
            return
        except KeyboardInterrupt:
            if stopping:
                return  # Ctrl-C reached the run in its worker
            raise
        except Exception as exc:  # a run's failure is reported, the campaign goes on
            error = f"{type(exc).__name__}: {exc}"
            failed[seed] = error
            tally.failed += 1
            log.warning("seed %d failed: %s", seed, error)
        if row is not None:
            runs_file.append(row)
            new[seed] = row
            tally.add(row)
        elapsed = time.monotonic() - t0
        finished = len(new) + len(failed)
        left = len(jobs) - finished
        eta = elapsed / finished * left if finished and not stopping else None
        if on_progress is not None:
            on_progress(ProgressEvent(seed=seed, row=row, error=error, tally=tally, elapsed_s=elapsed,
                                      eta_s=eta))

    try:
        try:
            for job in jobs:
                futures[executor.submit(run_seed, job)] = job.draw.seed
            for fut in cf.as_completed(futures):
                take(fut, stopping=False)
        except KeyboardInterrupt:
            interrupted = True
            for fut in futures:
                fut.cancel()
            running = [f for f in futures if not f.done()]
            if on_interrupt is not None:
                on_interrupt(len(running))
            for fut in cf.as_completed(running):
                take(fut, stopping=True)
    finally:
        runs_file.close()
    rows = sorted([*have.values(), *new.values()], key=lambda r: int(r["seed"]))
    return CampaignOutcome(rows=rows, new=len(new), skipped=len(have), failed=failed, interrupted=interrupted,
                           wall_time_s=time.monotonic() - t0, runs_path=out / RUNS_FILE)
