"""The layout of a run directory: what ``gcs serve`` and ``gcs demo`` write and ``gcs report`` reads.

A run directory holds ``zenoh.jsonl`` (every Zenoh sample of the fleet, one JSON object a
line, ``gcs.service.recorder``), one tlog per vehicle (``vehicle-<sysid>.tlog``), the
detection window's state (``lrt-state.json``, what a restarted ``gcs serve`` resumes), the
resolved configuration, and what the report adds (``summary.json``, PNGs, ``report.html``,
``telemetry.mcap``).
"""

from __future__ import annotations

__all__ = ["LRT_STATE", "ZENOH_LOG", "tlog_name"]

LRT_STATE = "lrt-state.json"
"""File name of the detection window's state inside a run directory (``gcs.service.loop.StateFile``)."""

ZENOH_LOG = "zenoh.jsonl"
"""File name of the Zenoh recording inside a run directory."""


def tlog_name(sysid: int) -> str:
    """File name of a vehicle's tlog inside a run directory: ``vehicle-<sysid>.tlog``."""
    return f"vehicle-{int(sysid)}.tlog"
