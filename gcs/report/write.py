"""Rendering a run report: ``summary.json``, PNGs, ``telemetry.mcap``, ``report.html``, ``scenario.json``.

``render`` loads a run directory, summarises it, draws the plots, writes the
MCAP for Foxglove (``gcs.report.mcap``; a failure is a warning of the report)
and the page. It keeps what an earlier ``summary.json`` holds and it does not compute,
and saves the world the run was judged in as ``SCENARIO_FILE``, so
``gcs report DIR`` can re-render the directory on any machine.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgspec

from gcs.report.html import REPORT_FILE, render_html
from gcs.report.load import RunDataError, load_run
from gcs.report.mcap import MCAP_FILE, write_mcap
from gcs.report.plots import (
    PLOT_FILES,
    _plot_detection,
    _plot_inter_vehicle,
    _plot_navigation,
    _plot_top_view,
    _plot_vehicle_target,
)
from gcs.report.summary import (
    DEFAULT_D1_M,
    DEFAULT_D2_M,
    DEFAULT_DT_S,
    DEFAULT_MAX_GAP_S,
    SUMMARY_FILE,
    _check_distances,
    run_geometry,
    summarize,
)
from protocol.world import Scenario, load_scenario

__all__ = ["SCENARIO_FILE", "render"]

SCENARIO_FILE = "scenario.json"
DEFAULT_SCENARIO = "paper"


def _previous_summary(d: Path) -> dict[str, Any]:
    p = d / SUMMARY_FILE
    if not p.is_file():
        return {}
    try:
        prev = json.loads(p.read_text())
    except (OSError, ValueError):
        return {}
    return prev if isinstance(prev, dict) else {}


def _json_safe(obj: Any) -> Any:
    """Infinite floats (a target phase that lasts for ever) as the strings ``"inf"``/``"-inf"``."""
    if isinstance(obj, float) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def _load_saved_scenario(path: Path) -> Scenario:
    try:
        # strict=False reads the "inf" strings of _json_safe back as floats.
        return msgspec.json.decode(path.read_bytes(), type=Scenario, strict=False)
    except (OSError, msgspec.DecodeError) as exc:
        raise RunDataError(f"{str(path)!r} is corrupt: {exc}; pass the scenario explicitly") from None


def render(directory: str | Path, scenario: Scenario | str | Path | None = None,
           d1_m: float | None = None, d2_m: float | None = None, *,
           extra: Mapping[str, Any] | None = None, fleet: str | None = None,
           dt_s: float = DEFAULT_DT_S, max_gap_s: float = DEFAULT_MAX_GAP_S) -> list[Path]:
    """Write ``summary.json``, the five PNGs, ``telemetry.mcap`` and ``report.html`` of a run directory.

    Parameters
    ----------
    directory : str or Path
        The run directory (tlogs and ``zenoh.jsonl``).
    scenario : Scenario, str or Path, optional
        The world flown (a Scenario, a built-in name or a scenario file). It is
        saved as ``scenario.json`` in the run directory, so the run re-renders
        anywhere. Default: that saved world, else the one the run's
        ``summary.json`` names, else ``"paper"``.
    d1_m, d2_m : float, optional
        Safety distances (m) of eqs. (3d), (3e). Default: the existing
        summary's, else the paper's 1.5 and 0.5.
    extra : mapping, optional
        Further JSON-ready fields for the summary (e.g. loop overruns, wall
        time). Computed fields win over them; fields of an existing summary
        that this function does not compute are kept, so re-rendering with
        ``gcs report`` does not lose what the live run added.
    fleet, dt_s, max_gap_s
        See ``load_run`` and ``run_geometry``.

    Returns
    -------
    list of Path
        The files written, ``summary.json`` first and ``report.html`` last
        (``scenario.json`` is written too, and not listed). ``telemetry.mcap``, before
        ``report.html``, is missing when it could not be written: the summary's
        ``warnings`` then say why.

    Raises
    ------
    RunDataError
        An incomplete or corrupt run directory (the message names the file).
    protocol.world.ScenarioError, ValueError
        An unknown scenario; bad distances.
    """
    d = Path(directory)
    prev = _previous_summary(d) if d.is_dir() else {}
    saved = d / SCENARIO_FILE
    if scenario is None and saved.is_file():
        scn, scn_name = _load_saved_scenario(saved), prev.get("scenario")
    else:
        if scenario is None:
            scenario = prev.get("scenario") or DEFAULT_SCENARIO
        if isinstance(scenario, Scenario):
            scn, scn_name = scenario, scenario.name
        else:
            scn, scn_name = load_scenario(scenario), str(scenario)
    d1 = float(d1_m if d1_m is not None else prev.get("d1_m", DEFAULT_D1_M))
    d2 = float(d2_m if d2_m is not None else prev.get("d2_m", DEFAULT_D2_M))
    _check_distances(d1, d2)
    run = load_run(d, fleet)
    g = run_geometry(run, dt_s, max_gap_s)
    computed = summarize(run, d1, d2, scenario=scn_name, dt_s=dt_s, max_gap_s=max_gap_s, geometry=g)
    summary = {**{k: v for k, v in prev.items() if k not in computed}, **(extra or {}), **computed}
    try:
        mcap: list[Path] = [write_mcap(d, scn, run=run)]
    except Exception as exc:  # the MCAP is a by-product: the report stands without it
        mcap = []
        summary["warnings"] = [*summary.get("warnings", []), f"{MCAP_FILE} not written: {exc!r}"]
    summary_path = d / SUMMARY_FILE
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    saved.write_bytes(msgspec.json.format(msgspec.json.encode(_json_safe(msgspec.to_builtins(scn))),
                                          indent=2) + b"\n")
    pngs = [
        _plot_top_view(run, g, scn, d / PLOT_FILES[0]),
        _plot_inter_vehicle(run, g, d1, d / PLOT_FILES[1]),
        _plot_vehicle_target(run, g, d2, d / PLOT_FILES[2]),
        _plot_navigation(run, g, d / PLOT_FILES[3]),
        _plot_detection(run, d / PLOT_FILES[4]),
    ]
    page = d / REPORT_FILE
    page.write_text(render_html(summary, [(p.name, p.read_bytes()) for p in pngs]), encoding="utf-8")
    return [summary_path, *pngs, *mcap, page]
