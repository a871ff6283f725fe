"""Run reports: load a recorded run directory, summarise it, render the paper's Fig. 5 and 6.

A run directory (written by ``gcs demo`` / ``gcs serve`` with ``gcs.service.recorder``
and the link manager) holds::

    vehicle-<sysid>.tlog   every MAVLink message received from that vehicle (pymavlink tlog:
                           8-byte big-endian Unix µs + the raw packet)
    zenoh.jsonl            every Zenoh sample of the fleet (gcs.service.recorder)

and ``render`` adds ``summary.json``, ``top_view.png`` (Fig. 5),
``inter_vehicle.png`` (Fig. 6a), ``vehicle_target.png`` (Fig. 6b),
``navigation.png`` (Fig. 6c), ``detection.png``, ``telemetry.mcap`` (the run for
Foxglove, ``gcs.report.mcap``), one self-contained ``report.html``, and
``scenario.json`` (the world the run was judged in, so the directory re-renders
on any machine). ``gcs report DIR`` calls ``render``
again on a finished run.

Time and frames of the loaded series are described in ``gcs.report.load``, the
grid and the distance rules of the summary (the safety constraints 3d and 3e)
in ``gcs.report.summary``.

Modules
-------
``gcs.report.load``
    Reading a run directory into a ``RunData`` (``load_run``, ``RunDataError``).
``gcs.report.summary``
    Geometry on a common grid and the summary (``run_geometry``, ``summarize``).
``gcs.report.plots``
    The figures (``PLOT_FILES``).
``gcs.report.html``
    The self-contained page (``render_html``).
``gcs.report.mcap``
    ``telemetry.mcap`` for Foxglove (``write_mcap``, ``MCAP_FILE``).
``gcs.report.write``
    ``render``, which writes all of the above into the run directory.
"""

from __future__ import annotations

from gcs.report.html import REPORT_FILE, render_html
from gcs.report.load import (
    CountStats,
    DetectionSeries,
    RunData,
    RunDataError,
    StateSeries,
    TargetSeries,
    VehicleSeries,
    load_run,
)
from gcs.report.plots import PLOT_FILES
from gcs.report.summary import (
    AIRBORNE_MIN_Z_M,
    DEFAULT_D1_M,
    DEFAULT_D2_M,
    DEFAULT_DT_S,
    DEFAULT_MAX_GAP_S,
    SUMMARY_FILE,
    SUMMARY_VERSION,
    RunGeometry,
    airborne_mask,
    hold_on_grid,
    interpolate_on_grid,
    run_geometry,
    summarize,
    summary_line,
)
from gcs.report.write import SCENARIO_FILE, render

__all__ = [
    "AIRBORNE_MIN_Z_M",
    "DEFAULT_D1_M",
    "DEFAULT_D2_M",
    "DEFAULT_DT_S",
    "DEFAULT_MAX_GAP_S",
    "PLOT_FILES",
    "REPORT_FILE",
    "SCENARIO_FILE",
    "SUMMARY_FILE",
    "SUMMARY_VERSION",
    "CountStats",
    "DetectionSeries",
    "RunData",
    "RunDataError",
    "RunGeometry",
    "StateSeries",
    "TargetSeries",
    "VehicleSeries",
    "airborne_mask",
    "hold_on_grid",
    "interpolate_on_grid",
    "load_run",
    "render",
    "render_html",
    "run_geometry",
    "summarize",
    "summary_line",
]
