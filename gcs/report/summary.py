"""Geometry and summary of a run: positions and distances on one grid, ``summary.json``.

``run_geometry`` puts every vehicle and the target on a common time grid and
computes the distances of the safety constraints; ``summarize`` turns a run
and its geometry into the summary written as ``SUMMARY_FILE``;
``summary_line`` says it in one line.

Distances (the safety constraints 3d and 3e)
--------------------------------------------
Vehicle and target positions are interpolated linearly onto one uniform grid
(``dt_s``, default 20 ms) over the span of the vehicles' telemetry; a grid
time more than ``max_gap_s`` (default 1 s) from telemetry on either side —
before the first sample, after the last, or inside a link outage — has no
position, so no distance is made up across a gap. On that grid:

- a vehicle is **airborne** when its last EXTENDED_SYS_STATE said in air,
  taking off or landing, or when its last HEARTBEAT said armed and it is more
  than ``AIRBORNE_MIN_Z_M`` = 0.1 m above the fleet origin (ENU z);
- ``min_inter_vehicle_m`` is the smallest distance between two vehicles
  *while both are airborne* (d1, eq. 3d, binds in the air only: vehicles may
  stand closer on the ground); ``min_inter_vehicle_all_m`` counts every time;
- ``min_vehicle_target_m`` is the smallest vehicle-target distance at *any*
  time (d2, eq. 3e, always binds); ``min_vehicle_target_airborne_m`` counts
  airborne vehicles only.

The decision fields of the summary come from the last ``detection`` sample:
``decision`` (``"inconclusive"`` when detector data was missing too long, then
``decision_reason`` says whose), ``refused_batches`` (count batches the ground
station refused, by reason) and ``data_link_up``. ``data_link_losses`` and
``data_link_down_s`` come from every sample: how often the samples went from
data link up to down, and the receive time from a sample saying down to the next.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.report.load import BoolArray, CountStats, FloatArray, RunData, RunDataError
from protocol.mavlink import mavlink

__all__ = [
    "AIRBORNE_MIN_Z_M",
    "DEFAULT_D1_M",
    "DEFAULT_D2_M",
    "DEFAULT_DT_S",
    "DEFAULT_MAX_GAP_S",
    "SUMMARY_FILE",
    "SUMMARY_VERSION",
    "RunGeometry",
    "airborne_mask",
    "hold_on_grid",
    "interpolate_on_grid",
    "run_geometry",
    "summarize",
    "summary_line",
]

SUMMARY_VERSION = 1
SUMMARY_FILE = "summary.json"

AIRBORNE_MIN_Z_M = 0.1
"""Height (m, ENU z above the fleet origin) above which an armed vehicle counts as airborne."""
DEFAULT_DT_S = 0.02
DEFAULT_MAX_GAP_S = 1.0
DEFAULT_D1_M = 1.5
"""The paper's inter-vehicle safety distance d1 (m, §III), used when neither caller nor run gives one."""
DEFAULT_D2_M = 0.5
"""The paper's vehicle-target safety distance d2 (m, §III)."""

_MAX_GRID_POINTS = 2_000_000
_AIRBORNE_LANDED = (
    mavlink.MAV_LANDED_STATE_IN_AIR,
    mavlink.MAV_LANDED_STATE_TAKEOFF,
    mavlink.MAV_LANDED_STATE_LANDING,
)


# --------------------------------------------------------------------------- geometry (pure)


def interpolate_on_grid(t_s: FloatArray, values: FloatArray, grid_s: FloatArray,
                        max_gap_s: float) -> FloatArray:
    """Linear interpolation of samples (n, k) onto ``grid_s`` (m,), NaN where there is no data.

    A grid time gets no value when it lies before the first or after the last
    sample, or between two samples more than ``max_gap_s`` apart. ``t_s`` must
    be increasing.
    """
    out = np.full((grid_s.size, values.shape[1]), np.nan)
    if t_s.size == 0:
        return out
    if t_s.size == 1:
        near = np.abs(grid_s - t_s[0]) <= max_gap_s / 2
        out[near] = values[0]
        return out
    for k in range(values.shape[1]):
        out[:, k] = np.interp(grid_s, t_s, values[:, k])
    lo = np.clip(np.searchsorted(t_s, grid_s, side="right") - 1, 0, t_s.size - 2)
    gap = t_s[lo + 1] - t_s[lo]
    on_sample = (grid_s == t_s[lo]) | (grid_s == t_s[lo + 1])
    bad = (grid_s < t_s[0]) | (grid_s > t_s[-1]) | ((gap > max_gap_s) & ~on_sample)
    out[bad] = np.nan
    return out


def hold_on_grid(t_s: FloatArray, values: NDArray[Any], grid_s: FloatArray, default: Any) -> NDArray[Any]:
    """Zero-order hold: at each grid time the last sample at or before it, ``default`` before the first."""
    idx = np.searchsorted(t_s, grid_s, side="right") - 1
    out = np.full(grid_s.shape, default, dtype=values.dtype if values.size else np.asarray(default).dtype)
    ok = idx >= 0
    if values.size:
        out[ok] = values[idx[ok]]
    return out


def airborne_mask(z_enu_m: FloatArray, armed: BoolArray, landed_state: NDArray[np.int64]) -> BoolArray:
    """Airborne: landed state in air / taking off / landing, or armed and above ``AIRBORNE_MIN_Z_M``.

    Parameters
    ----------
    z_enu_m : array
        Height above the fleet origin (m, ENU z); NaN where unknown.
    armed : array of bool
        HEARTBEAT armed flag.
    landed_state : array of int
        MAV_LANDED_STATE from EXTENDED_SYS_STATE (UNDEFINED where none was received).
    """
    in_air = np.isin(landed_state, _AIRBORNE_LANDED)
    with np.errstate(invalid="ignore"):
        high = np.nan_to_num(z_enu_m, nan=-np.inf) > AIRBORNE_MIN_Z_M
    return in_air | (armed & high)


@dataclass(frozen=True, eq=False)
class RunGeometry:
    """Positions and distances on the common grid (``grid_s``: Unix s, shape (m,)).

    ``pos_enu_m`` (N, m, 3) per vehicle in ``sysids`` order, ``airborne`` (N, m);
    ``target_enu_m`` (m, 3); ``pairs`` (P, 2) sysids with ``inter_m`` (P, m) and
    ``both_airborne`` (P, m); ``vehicle_target_m`` (N, m). NaN where unknown.
    """

    grid_s: FloatArray
    sysids: tuple[int, ...]
    pos_enu_m: FloatArray
    airborne: BoolArray
    target_enu_m: FloatArray
    pairs: NDArray[np.int64]
    inter_m: FloatArray
    both_airborne: BoolArray
    vehicle_target_m: FloatArray
    dt_s: float


def run_geometry(run: RunData, dt_s: float = DEFAULT_DT_S,
                 max_gap_s: float = DEFAULT_MAX_GAP_S) -> RunGeometry:
    """Interpolate every vehicle and the target onto one grid and compute the distances of (3d), (3e)."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s = {dt_s!r}: must be a positive number of seconds")
    if not (math.isfinite(max_gap_s) and max_gap_s > 0):
        raise ValueError(f"max_gap_s = {max_gap_s!r}: must be a positive number of seconds")
    sysids = tuple(run.sysids)
    spans = [(v.t_s[0], v.t_s[-1]) for v in run.vehicles.values() if v.t_s.size]
    if spans:
        start, end = min(a for a, _ in spans), max(b for _, b in spans)
        n = math.floor((end - start) / dt_s + 1e-9) + 1
        if n > _MAX_GRID_POINTS:
            raise RunDataError(
                f"{str(run.directory)!r}: telemetry spans {end - start:.0f} s, too long for a {dt_s} s grid "
                "(a corrupt tlog timestamp?); pass a larger dt_s")
        grid = start + dt_s * np.arange(n)
    else:
        grid = np.zeros(0)
    pos = np.stack([interpolate_on_grid(run.vehicles[s].t_s, run.vehicles[s].pos_enu_m, grid, max_gap_s)
                    for s in sysids]) if sysids else np.zeros((0, grid.size, 3))
    air = np.zeros((len(sysids), grid.size), bool)
    for i, s in enumerate(sysids):
        v = run.vehicles[s]
        armed = hold_on_grid(v.heartbeat_t_s, v.armed, grid, False)
        landed = hold_on_grid(v.landed_t_s, v.landed_state, grid, mavlink.MAV_LANDED_STATE_UNDEFINED)
        air[i] = airborne_mask(pos[i, :, 2], armed, landed) & np.isfinite(pos[i, :, 0])
    target = interpolate_on_grid(run.target.t_s, run.target.pos_enu_m, grid, max_gap_s)
    pairs = np.array([(i, j) for i in range(len(sysids)) for j in range(i + 1, len(sysids))],
                     dtype=np.int64).reshape(-1, 2)
    inter = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=-1)
    both = air[pairs[:, 0]] & air[pairs[:, 1]]
    vt = np.linalg.norm(pos - target[None], axis=-1)
    sys_arr = np.asarray(sysids, dtype=np.int64)
    return RunGeometry(grid_s=grid, sysids=sysids, pos_enu_m=pos, airborne=air, target_enu_m=target,
                       pairs=sys_arr[pairs], inter_m=inter.reshape(len(pairs), grid.size),
                       both_airborne=both.reshape(len(pairs), grid.size),
                       vehicle_target_m=vt.reshape(len(sysids), grid.size),
                       dt_s=dt_s)


def _argmin(values: FloatArray, mask: BoolArray | None = None) -> tuple[int, int] | None:
    """Index (row, column) of the smallest finite value where ``mask``; None if there is none."""
    v = np.where(np.isfinite(values) & (True if mask is None else mask), values, np.inf)
    if v.size == 0 or not np.isfinite(v.min()):
        return None
    r, c = np.unravel_index(int(np.argmin(v)), v.shape)
    return int(r), int(c)


# --------------------------------------------------------------------------- summary (pure)


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def summarize(run: RunData, d1_m: float, d2_m: float, *, scenario: str | None = None,
              dt_s: float = DEFAULT_DT_S, max_gap_s: float = DEFAULT_MAX_GAP_S,
              geometry: RunGeometry | None = None) -> dict[str, Any]:
    """The run's summary (``summary.json``): decision, bounds, safety-distance minima, bookkeeping.

    Parameters
    ----------
    run : RunData
        From ``load_run``.
    d1_m, d2_m : float
        Safety distances (m) of eqs. (3d) and (3e) the run is judged against; 0 < d2 < d1.
    scenario : str, optional
        Scenario name or path, recorded so ``gcs report`` can re-render with it.
    dt_s, max_gap_s : float
        Grid step and longest interpolated telemetry gap (s), see the module docstring.
    geometry : RunGeometry, optional
        ``run_geometry(run, dt_s, max_gap_s)`` if already computed.

    Returns
    -------
    dict
        JSON-ready (non-finite numbers are None). ``radioactive`` is None when
        the run has not decided (``decision`` is then ``"pending"``, or
        ``"none"`` without any detection sample). Times ``*_at_s`` of minima
        are seconds since ``t0_unix_s``; ``decided_at_s`` is the ground
        station's own.
    """
    _check_distances(d1_m, d2_m)
    g = geometry if geometry is not None else run_geometry(run, dt_s, max_gap_s)
    t0 = run.t0_s
    last = run.detection.last
    decision = last.decision if last is not None else "none"
    radioactive = {"radioactive": True, "not_radioactive": False}.get(decision)
    link = run.detection.data_link_up
    down_spans = np.diff(run.detection.t_s)[~link[:-1]] if link.size else np.zeros(0)
    solved = np.flatnonzero(np.isfinite(run.formation_pmd_bound))  # samples of a solved formation

    def at(col: int) -> float:
        return round(float(g.grid_s[col] - t0), 6)

    out: dict[str, Any] = {
        "v": SUMMARY_VERSION,
        "fleet": run.fleet,
        "scenario": scenario,
        "n_vehicles": len(g.sysids),
        "sysids": list(g.sysids),
        "d1_m": float(d1_m),
        "d2_m": float(d2_m),
        "radioactive": radioactive,
        "decision": decision,
        "decided_at_s": _num(last.decided_at_s) if last is not None else None,
        "pmd_bound": _num(last.pmd_bound) if last is not None else None,
        "pfa_bound": _num(last.pfa_bound) if last is not None else None,
        "statistic": _num(last.statistic) if last is not None else None,
        "threshold": _num(last.threshold) if last is not None else None,
        "feasible": last.feasible if last is not None else None,
        "pmd_bound_projected": _num(last.pmd_bound_projected) if last is not None else None,
        "deadline_s": _num(last.deadline_s) if last is not None else None,
        "elapsed_s": _num(last.elapsed_s) if last is not None else None,
        "gaps": last.gaps if last is not None else None,
        "decision_reason": last.reason if last is not None else None,
        "refused_batches": dict(sorted(last.refused.items())) if last is not None else {},
        "data_link_up": last.data_link_up if last is not None else None,
        "data_link_losses": int(np.sum(link[:-1] & ~link[1:])) + int(link.size > 0 and not link[0]),
        "data_link_down_s": round(float(down_spans.sum()), 6),
        "formation_pmd_bound": float(run.formation_pmd_bound[solved[-1]]) if solved.size else None,
        "formation_d1_m": _num(run.formation_d_m[solved[-1], 0]) if solved.size else None,
        "formation_d2_m": _num(run.formation_d_m[solved[-1], 1]) if solved.size else None,
    }

    both = _argmin(g.inter_m, g.both_airborne)
    anyt = _argmin(g.inter_m)
    vt = _argmin(g.vehicle_target_m)
    vt_air = _argmin(g.vehicle_target_m, g.airborne)
    out["min_inter_vehicle_m"] = float(g.inter_m[both]) if both else None
    out["min_inter_vehicle_pair"] = [int(x) for x in g.pairs[both[0]]] if both else None
    out["min_inter_vehicle_at_s"] = at(both[1]) if both else None
    out["min_inter_vehicle_all_m"] = float(g.inter_m[anyt]) if anyt else None
    out["min_vehicle_target_m"] = float(g.vehicle_target_m[vt]) if vt else None
    out["min_vehicle_target_sysid"] = g.sysids[vt[0]] if vt else None
    out["min_vehicle_target_at_s"] = at(vt[1]) if vt else None
    out["min_vehicle_target_airborne_m"] = float(g.vehicle_target_m[vt_air]) if vt_air else None
    with np.errstate(invalid="ignore"):
        d1_bad = np.any((g.inter_m < d1_m) & g.both_airborne, axis=0)
        d2_bad = np.any(g.vehicle_target_m < d2_m, axis=0)
    out["d1_violated_s"] = round(float(d1_bad.sum()) * g.dt_s, 3)
    out["d2_violated_s"] = round(float(d2_bad.sum()) * g.dt_s, 3)
    out["d1_ok"] = None if both is None else bool(out["min_inter_vehicle_m"] >= d1_m)
    out["d2_ok"] = None if vt is None else bool(out["min_vehicle_target_m"] >= d2_m)
    out["airborne_rule"] = (f"landed_state in_air/takeoff/landing, or armed and z > {AIRBORNE_MIN_Z_M} m; "
                            "d1 counted while both vehicles are airborne, d2 at all times")
    out["t0_unix_s"] = t0
    ends = [a[-1] for a in (run.target.t_s, run.detection.t_s, run.formation_t_s) if a.size]
    ends += [v.t_s[-1] for v in run.vehicles.values() if v.t_s.size]
    ends += [v.heartbeat_t_s[-1] for v in run.vehicles.values() if v.heartbeat_t_s.size]
    out["duration_s"] = round(max(ends) - t0, 6) if ends else 0.0
    out["grid_dt_s"] = g.dt_s
    out["max_gap_s"] = max_gap_s

    vehicles: dict[str, Any] = {}
    for i, s in enumerate(g.sysids):
        v = run.vehicles[s]
        c = run.counts.get(s, CountStats())
        hb_gaps, pos_gaps = np.diff(v.heartbeat_t_s), np.diff(v.t_s)
        z = v.pos_enu_m[:, 2]
        st = run.states.get(s)
        link = st.link_up if st is not None else np.zeros(0, bool)
        vehicles[str(s)] = {
            "positions": int(v.t_s.size),
            "heartbeats": int(v.heartbeat_t_s.size),
            "airborne_s": round(float(g.airborne[i].sum()) * g.dt_s, 3),
            "max_altitude_m": float(np.nanmax(z)) if np.isfinite(z).any() else None,
            "max_heartbeat_gap_s": round(float(hb_gaps.max()), 6) if hb_gaps.size else None,
            "max_position_gap_s": round(float(pos_gaps.max()), 6) if pos_gaps.size else None,
            "link_losses": int(np.sum(link[:-1] & ~link[1:])),
            "count_batches": c.batches,
            "counts": c.counts,
            "missing_count_batches": c.missing_batches,
        }
    out["vehicles"] = vehicles
    nodes: dict[str, dict[str, int]] = {}
    for _, node, alive in run.liveliness:
        entry = nodes.setdefault(node, {"appeared": 0, "disappeared": 0})
        entry["appeared" if alive else "disappeared"] += 1
    out["liveliness"] = nodes
    out["zenoh_samples"] = dict(run.zenoh_samples)
    out["zenoh_malformed"] = run.zenoh_malformed
    out["warnings"] = list(run.warnings)
    return out


def summary_line(summary: Mapping[str, Any]) -> str:
    """One line saying what a run decided and how close the vehicles came (for terminals and logs)."""
    def m(key: str) -> str:
        v = summary.get(key)
        return "n/a" if v is None else f"{v:.2f} m"

    decision = summary.get("decision", "none")
    if decision in ("radioactive", "not_radioactive"):
        at = summary.get("decided_at_s")
        head = f"decided {'RADIOACTIVE' if decision == 'radioactive' else 'NOT radioactive'}" + (
            f" at {at:.1f} s" if at is not None else "")
        pfa, pmd = (math.nan if summary.get(k) is None else summary[k] for k in ("pfa_bound", "pmd_bound"))
        bounds = f"PFA <= {pfa:.2g}, PMD <= {pmd:.2g}"
    elif decision == "inconclusive":
        at = summary.get("decided_at_s")
        head = "INCONCLUSIVE" + (f" at {at:.1f} s" if at is not None else "")
        bounds = summary.get("decision_reason") or "detector data missing"
    else:
        head, bounds = "no decision", f"detection {decision}"
    return (f"{head} ({bounds}); min inter-vehicle {m('min_inter_vehicle_m')} airborne "
            f"(d1 {summary.get('d1_m')} m), min vehicle-target {m('min_vehicle_target_m')} "
            f"(d2 {summary.get('d2_m')} m)")


def _check_distances(d1_m: float, d2_m: float) -> None:
    for name, v in (("d1_m", d1_m), ("d2_m", d2_m)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} = {v!r}: must be a positive distance in metres")
    if not d2_m < d1_m:
        raise ValueError(f"d2_m = {d2_m!r}: must be below d1_m = {d1_m!r} (d2 < d1)")
