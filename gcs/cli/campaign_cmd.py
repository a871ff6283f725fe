"""``gcs campaign`` and ``gcs campaign-report``: Monte-Carlo campaigns over seeds, and their report.

Bad arguments (runs < 1, a hot fraction outside [0, 1], a scheduler that cannot be reached, a
directory of another campaign) print one line ``gcs campaign: ...`` and exit with code 2 before
any run starts. Progress: a rich bar on a terminal, else one line per finished run. Exit codes:
0 every run finished, 1 some runs failed (their seeds are run again by the next call), 130
stopped by Ctrl-C (every finished row kept), 2 bad arguments.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from gcs.cli.config_cmd import load_or_exit

__all__ = ["campaign", "campaign_report", "register"]

BAD_ARGS_EXIT = 2
FAILED_EXIT = 1
INTERRUPTED_EXIT = 130


def _fail(msg: str, cmd: str = "gcs campaign") -> typer.Exit:
    typer.echo(f"{cmd}: {msg}", err=True)
    return typer.Exit(BAD_ARGS_EXIT)


def _duration(s: float | None) -> str:
    if s is None:
        return "--"
    s = round(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _ratio(k: int, n: int) -> str:
    return f"{k}/{n}" + (f" = {k / n:.2f}" if n else "")


class _Lines:
    """Progress as one line per finished run (not a terminal)."""

    def __init__(self, total: int) -> None:
        self.total = total

    def start(self, todo: int, skipped: int) -> None:
        typer.echo(f"{todo} run(s) to go, {skipped} already in the campaign")

    def update(self, ev: Any) -> None:
        t = ev.tally
        if ev.row is None:
            what = f"FAILED: {ev.error}"
        else:
            r = ev.row
            at = f" at {r['decided_at_s']:.1f} s" if r.get("decided_at_s") is not None else ""
            what = f"{'hot ' if r['hot'] else 'cold'} {r.get('decision') or 'no decision'}{at}"
        typer.echo(f"[{t.done + t.failed:>{len(str(self.total))}}/{self.total}] seed {ev.seed}: {what} | "
                   f"hot P_D {_ratio(t.detected, t.hot)} | cold false alarms {t.false_alarms}/{t.cold} | "
                   f"ETA {_duration(ev.eta_s)}")

    def close(self) -> None:
        pass


class _Bar:
    """Progress as a rich bar (a terminal)."""

    def __init__(self, total: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.total = total
        self._p = Progress(TextColumn("campaign"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("{task.fields[stats]}"), TimeElapsedColumn(), TextColumn("ETA"),
                           TimeRemainingColumn(), transient=False)
        self._task = self._p.add_task("campaign", total=total, stats="")
        self._p.start()

    def start(self, todo: int, skipped: int) -> None:
        self._p.update(self._task, completed=skipped)
        if skipped:
            self._p.console.print(f"{skipped} run(s) already in the campaign, {todo} to go")

    def update(self, ev: Any) -> None:
        t = ev.tally
        if ev.row is None:
            self._p.console.print(f"seed {ev.seed} FAILED: {ev.error}")
        stats = f"hot P_D {_ratio(t.detected, t.hot)} | cold FA {t.false_alarms}/{t.cold}"
        if t.failed:
            stats += f" | failed {t.failed}"
        self._p.update(self._task, completed=t.done + t.failed, stats=stats)

    def close(self) -> None:
        self._p.stop()


def campaign(
    config: Annotated[Path | None, typer.Option("--config", help="Deployment TOML file.")] = None,
    runs: Annotated[int | None, typer.Option("--runs", help="Number of seeds N (>= 1).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Campaign directory (campaign.json, runs.jsonl, "
                                             "report.html).")] = None,
    hot_fraction: Annotated[float, typer.Option(
        "--hot-fraction", help="Share F of hot seeds, in [0, 1].")] = 0.5,
    first_seed: Annotated[int, typer.Option("--first-seed", help="First seed S: seeds S .. S+N-1.")] = 0,
    scheduler: Annotated[str | None, typer.Option(
        "--scheduler", help="Dask scheduler address tcp://HOST:PORT (default: local processes).")] = None,
    workers: Annotated[int | None, typer.Option(
        "--workers", help="Local processes K (default: the CPU count); with --scheduler, wait for K "
                          "workers.")] = None,
    max_time: Annotated[float | None, typer.Option(
        "--max-time", help="Simulated time limit of a run, s (default: the deadline + 60).")] = None,
    spawn_jitter: Annotated[float, typer.Option("--spawn-jitter", help="Spawn jitter disc radius, m.")] = 0.5,
    target_t0_max: Annotated[float, typer.Option(
        "--target-t0-max", help="Longest start offset of the target along its path, s.")] = 4.0,
    target_shift: Annotated[float, typer.Option(
        "--target-shift", help="Disc radius the target's path moves in, m.")] = 0.25,
    track_noise: Annotated[float, typer.Option(
        "--track-noise", help="Sigma of the Gaussian noise on the target track's x, y, m.")] = 0.05,
    connect_timeout: Annotated[float, typer.Option(
        "--connect-timeout", help="Seconds to reach the Dask scheduler (and its workers).")] = 10.0,
    report_only: Annotated[bool, typer.Option(
        "--report-only", help="Only re-render the report of --out from its runs.jsonl.")] = False,
) -> None:
    """Monte-Carlo campaign: lockstep runs over seeds, hot and cold, locally or on a Dask cluster."""
    if out is None:
        raise _fail("--out DIR is required")
    if report_only:
        _render(out, "gcs campaign")
        return
    if config is None:
        raise _fail("--config FILE is required")
    if runs is None:
        raise _fail("--runs N is required")
    if workers is not None and workers < 1:
        raise _fail(f"--workers must be at least 1, got {workers}")
    if not connect_timeout > 0:
        raise _fail(f"--connect-timeout must be > 0, got {connect_timeout}")
    from gcs.campaign import CampaignError, CampaignSpec, DrawParams, run_campaign
    from gcs.campaign.executors import campaign_executor
    from gcs.campaign.store import check_campaign

    try:
        params = DrawParams(spawn_jitter_m=spawn_jitter, target_t0_max_s=target_t0_max,
                            target_shift_m=target_shift, track_noise_m=track_noise)
    except ValueError as exc:
        raise _fail(str(exc).replace("DrawParams.", "")) from None
    # Before the configuration: a bad count or fraction is reported as such, whatever the file.
    for ok, msg in ((runs >= 1, f"--runs must be at least 1, got {runs}"),
                    (0.0 <= hot_fraction <= 1.0, f"--hot-fraction must be in [0, 1], got {hot_fraction}"),
                    (first_seed >= 0, f"--first-seed must be >= 0, got {first_seed}")):
        if not ok:
            raise _fail(msg)
    cfg = load_or_exit(config)
    try:
        spec = CampaignSpec(cfg=cfg, runs=runs, first_seed=first_seed, hot_fraction=hot_fraction,
                            draw_params=params, max_time_s=max_time)
    except ValueError as exc:
        raise _fail(str(exc)) from None
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:  # a directory of another campaign is refused before any worker starts
        check_campaign(out, spec.identity())
    except CampaignError as exc:
        raise _fail(str(exc)) from None

    def stopping(running: int) -> None:
        typer.echo(f"stopping: waiting for the {running} run(s) handed to workers (Ctrl-C again to "
                   "abandon them)" if running else "stopping", err=True)

    try:
        with campaign_executor(scheduler, workers, connect_timeout_s=connect_timeout) as (ex, info):
            typer.echo(f"campaign {out}: seeds {first_seed}..{first_seed + runs - 1}, hot fraction "
                       f"{hot_fraction:g}, on {info.description}")
            show: _Lines | _Bar = _Bar(runs) if sys.stdout.isatty() else _Lines(runs)
            try:
                outcome = run_campaign(spec, out, ex, on_start=show.start, on_progress=show.update,
                                       on_interrupt=stopping)
            finally:
                show.close()
    except KeyboardInterrupt:
        from gcs.campaign import read_rows

        kept = len(read_rows(out / "runs.jsonl"))
        typer.echo(f"abandoned the runs in progress: {kept} finished run(s) kept in {out / 'runs.jsonl'}",
                   err=True)
        raise typer.Exit(INTERRUPTED_EXIT) from None
    except CampaignError as exc:
        raise _fail(str(exc)) from None
    except ValueError as exc:  # draws the scenario cannot hold
        raise _fail(str(exc)) from None
    from gcs.campaign.stats import summarise

    s = summarise(outcome.rows, {})
    pd = s["p_detect_ci95"]
    fa = s["p_false_alarm_ci95"]
    typer.echo(
        f"campaign: {len(outcome.rows)}/{runs} runs ({outcome.new} new, {outcome.skipped} resumed) in "
        f"{outcome.wall_time_s:.1f} s; hot P_D {_ratio(s['detected'], s['hot_runs'])}"
        + (f" [{pd[0]:.2f}, {pd[1]:.2f}]" if pd else "")
        + f"; cold false alarms {_ratio(s['false_alarms'], s['cold_runs'])}"
        + (f" [{fa[0]:.2f}, {fa[1]:.2f}]" if fa else "") + f"; contacts {s['contacts']}")
    _render(out, "gcs campaign")
    if outcome.interrupted:
        typer.echo(f"interrupted: {len(outcome.rows)} finished run(s) kept in {outcome.runs_path}; run the "
                   "same command again to go on", err=True)
        raise typer.Exit(INTERRUPTED_EXIT)
    if outcome.failed:
        seeds = ", ".join(str(k) for k in sorted(outcome.failed))
        typer.echo(f"{len(outcome.failed)} run(s) failed (seeds {seeds}); the next call runs them again",
                   err=True)
        raise typer.Exit(FAILED_EXIT)


def _render(out: Path, cmd: str) -> None:
    from gcs.campaign import CampaignError
    from gcs.campaign.report import REPORT_FILE, render_campaign

    try:
        paths = render_campaign(out)
    except CampaignError as exc:
        raise _fail(str(exc), cmd) from None
    typer.echo(f"report: {paths[REPORT_FILE]}")


def campaign_report(
    directory: Annotated[Path, typer.Argument(help="Campaign directory (campaign.json, runs.jsonl).")],
) -> None:
    """Re-render a campaign's report.html and plots from its runs.jsonl."""
    _render(directory, "gcs campaign-report")


def register(app: typer.Typer) -> None:
    """Add ``campaign`` and ``campaign-report`` to the ``gcs`` command line."""
    app.command("campaign")(campaign)
    app.command("campaign-report")(campaign_report)
