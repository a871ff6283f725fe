"""The figures of a run report: the paper's Fig. 5 and 6 and the detection plot, as PNGs.

Each ``_plot_*`` function draws one figure of ``PLOT_FILES`` from a ``RunData``
and its ``RunGeometry`` and saves it. Time axes show seconds since the earliest
recorded sample (``RunData.t0_s``); positions are ENU metres in the fleet frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from gcs.report.load import BoolArray, FloatArray, RunData
from gcs.report.summary import RunGeometry
from protocol.world import Box, Cylinder, Scenario, Sphere

__all__ = ["PLOT_FILES"]

PLOT_FILES = ("top_view.png", "inter_vehicle.png", "vehicle_target.png", "navigation.png", "detection.png")

_FIG_SIZE = (7.0, 4.2)
_PNG_META = {"Software": None}


def _color(i: int) -> str:
    return f"C{i % 10}"


def _rel(t: FloatArray, t0: float) -> FloatArray:
    return t - t0


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _save(fig: Figure, path: Path, bottom: float = 0.1) -> Path:
    # Fixed margins: matplotlib's constrained layout costs ~40 % more per figure and the sizes are fixed.
    fig.subplots_adjust(left=0.12, right=0.97, bottom=bottom, top=0.93, hspace=0.12)
    fig.savefig(path, format="png", dpi=110, metadata=_PNG_META)
    return path


def _plot_top_view(run: RunData, g: RunGeometry, scenario: Scenario, path: Path) -> Path:
    """Fig. 5: target and vehicle trajectories in the x-y plane (ENU m), obstacles and geofence."""
    fig = Figure(figsize=(6.4, 7.0))
    ax = fig.add_subplot()
    ws = scenario.workspace
    ax.add_patch(Rectangle((ws.min[0], ws.min[1]), ws.max[0] - ws.min[0], ws.max[1] - ws.min[1],
                           fill=False, ls="--", ec="0.5", label="geofence"))
    for k, ob in enumerate(scenario.obstacles):
        kw = {"fc": "0.75", "ec": "0.35", "label": "obstacles" if k == 0 else None}
        if isinstance(ob, Box):
            ax.add_patch(Rectangle((ob.center[0] - ob.size[0] / 2, ob.center[1] - ob.size[1] / 2),
                                   ob.size[0], ob.size[1], **kw))
        elif isinstance(ob, (Cylinder, Sphere)):
            ax.add_patch(Circle((ob.center[0], ob.center[1]), ob.radius, **kw))
    tp = run.target.pos_enu_m
    if tp.size:
        ax.plot(tp[:, 0], tp[:, 1], color="k", lw=2.0, label="target")
        ax.plot(tp[0, 0], tp[0, 1], "o", color="k", ms=5)
    for i, s in enumerate(g.sysids):
        p = run.vehicles[s].pos_enu_m
        if not p.size:
            continue
        ax.plot(p[:, 0], p[:, 1], ls="--", color=_color(i), lw=1.3, label=f"MAV {s}")
        ax.plot(p[0, 0], p[0, 1], "o", color=_color(i), ms=5)
        ax.plot(p[-1, 0], p[-1, 1], "x", color=_color(i), ms=7)
    ax.set_xlim(ws.min[0] - 0.5, ws.max[0] + 0.5)
    ax.set_ylim(ws.min[1] - 0.5, ws.max[1] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"Top view, scenario {scenario.name!r} (cf. Fig. 5); o start, x end")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=6, fontsize=8, frameon=False)
    return _save(fig, path, bottom=0.14)


def _distance_plot(t: FloatArray, series: list[tuple[str, FloatArray, BoolArray]], limit: float,
                   limit_name: str, title: str, path: Path, empty: str) -> Path:
    fig = Figure(figsize=_FIG_SIZE)
    ax = fig.add_subplot()
    for i, (label, d, counted) in enumerate(series):
        ax.plot(t, d, color=_color(i), lw=0.8, alpha=0.35)
        ax.plot(t, np.where(counted, d, np.nan), color=_color(i), lw=1.5, label=label)
    ax.axhline(limit, color="k", ls="--", lw=1.2, label=f"{limit_name} = {limit:g} m")
    if not series or not any(np.isfinite(d).any() for _, d, _ in series):
        _no_data(ax, empty)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0.0)
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def _plot_inter_vehicle(run: RunData, g: RunGeometry, d1_m: float, path: Path) -> Path:
    """Fig. 6a: pairwise vehicle distances (m) against d1; faint where a vehicle is on the ground."""
    series = [(f"MAV {a}-{b}", g.inter_m[k], g.both_airborne[k]) for k, (a, b) in enumerate(g.pairs)]
    return _distance_plot(_rel(g.grid_s, run.t0_s), series, d1_m, "d1",
                          "Inter-vehicle distance (cf. Fig. 6a); faint: not both airborne", path,
                          "fewer than two vehicles")


def _plot_vehicle_target(run: RunData, g: RunGeometry, d2_m: float, path: Path) -> Path:
    """Fig. 6b: each vehicle's distance to the target (m) against d2; faint while on the ground."""
    series = [(f"MAV {s}", g.vehicle_target_m[i], g.airborne[i]) for i, s in enumerate(g.sysids)]
    return _distance_plot(_rel(g.grid_s, run.t0_s), series, d2_m, "d2",
                          "Vehicle-target distance (cf. Fig. 6b); faint: on the ground", path,
                          "no target track recorded")


def _plot_navigation(run: RunData, g: RunGeometry, path: Path) -> Path:
    """Fig. 6c: navigation-function value phi (eq. 7) of each vehicle's planner over time."""
    fig = Figure(figsize=_FIG_SIZE)
    ax = fig.add_subplot()
    drawn = False
    order = {s: i for i, s in enumerate(g.sysids)}
    for s, st in run.states.items():
        if np.isfinite(st.phi).any():
            ax.plot(_rel(st.t_s, run.t0_s), st.phi, color=_color(order.get(s, len(order) + s)),
                    lw=1.3, label=f"MAV {s}")
            drawn = True
    if drawn:
        ax.legend(loc="upper right", fontsize=8)
    else:
        _no_data(ax, "no navigation-function values recorded")
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("navigation function phi")
    ax.set_title("Navigation function (cf. Fig. 6c)")
    return _save(fig, path)


def _decided_at(run: RunData) -> tuple[float, str] | None:
    """Receive time of the first sample that carries a decision, and the decision."""
    for t, d in zip(run.detection.t_s, run.detection.decision, strict=True):
        if d != "pending":
            return float(t), d
    return None


def _shade_runs(ax: Any, t: FloatArray, mask: BoolArray, label: str) -> None:
    """Shade each stretch of ``t`` where ``mask`` holds (one legend entry for all)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    for k, (i, j) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(t[i], t[min(j, t.size - 1)], color="0.85", zorder=0, label=label if k == 0 else None)


def _scale_statistic(ax: Any, stat: FloatArray, threshold: FloatArray) -> None:
    """Y limits over the statistic and the thresholds within a few times its range."""
    s = stat[np.isfinite(stat)]
    if not s.size:
        return
    lo, hi = float(min(s.min(), 0.0)), float(max(s.max(), 0.0))
    reach = 3.0 * max(hi - lo, 10.0)
    thr = threshold[np.isfinite(threshold)]
    near = thr[(thr > lo - reach) & (thr < hi + reach)]
    if near.size:
        lo, hi = min(lo, float(near.min())), max(hi, float(near.max()))
    pad = 0.08 * max(hi - lo, 1.0)
    ax.set_ylim(lo - pad, hi + pad)


def _plot_detection(run: RunData, path: Path) -> Path:
    """LRT statistic against its threshold (eqs. 2-3), PFA and PMD bounds on a log axis, decision time.

    Where the test had no finite threshold (too little information yet) the stretch is shaded and
    no threshold is drawn; the PMD bound projected for the deadline is drawn beside the bound of
    the data so far. The statistic's axis is scaled to the statistic and to thresholds within
    reach of it, so that a threshold far out of reach does not flatten the statistic to a line.
    """
    det = run.detection
    fig = Figure(figsize=(7.0, 5.6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    t = _rel(det.t_s, run.t0_s)
    if det.t_s.size:
        ax1.plot(t, det.statistic, color="C0", lw=1.5, label="LRT statistic")
        ax1.plot(t, det.threshold, color="C1", ls="--", lw=1.2, label="threshold")
        _shade_runs(ax1, t, ~det.feasible, "no finite threshold (too little information)")
        _scale_statistic(ax1, det.statistic, det.threshold)
        ax2.semilogy(t, np.where(det.pfa_bound > 0, det.pfa_bound, np.nan), color="C2", label="PFA bound")
        ax2.semilogy(t, np.where(det.pmd_bound > 0, det.pmd_bound, np.nan), color="C3", label="PMD bound")
        if np.isfinite(det.pmd_bound_projected).any():
            projected = np.where(det.pmd_bound_projected > 0, det.pmd_bound_projected, np.nan)
            ax2.semilogy(t, projected, color="C4", ls=":", lw=1.6,
                         label="PMD bound at the deadline (projected)")
        decided = _decided_at(run)
        if decided is not None:
            td, what = decided
            for ax in (ax1, ax2):
                ax.axvline(td - run.t0_s, color="k", ls=":", lw=1.2,
                           label=f"decided {what.replace('_', ' ')} at {td - run.t0_s:.1f} s")
        ax1.legend(loc="upper left", fontsize=8)
        ax2.legend(loc="center right", fontsize=8)
    else:
        _no_data(ax1, "no detection samples recorded")
    ax1.set_ylabel("log-likelihood ratio")
    ax1.set_title("Detection: likelihood-ratio test and Chernoff bounds")
    ax2.set_ylabel("probability bound")
    ax2.set_xlabel("time (s)")
    return _save(fig, path)
