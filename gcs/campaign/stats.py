"""A campaign's numbers from its rows: detection and false-alarm rates with exact intervals.

``summarise(rows, meta)`` is what ``report.html`` tabulates, ``summary.json`` holds and
``gcs campaign`` prints at the end; ``clopper_pearson`` the exact binomial interval
(``scipy.stats.binomtest``). Pure: rows in, plain data out.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import binomtest

__all__ = ["clopper_pearson", "summarise", "values"]


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval of a binomial proportion k/n; (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    ci = binomtest(k, n).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


def values(rows: list[dict[str, Any]], key: str) -> np.ndarray:
    """The non-null values of ``key`` in ``rows``, as floats."""
    return np.asarray([r[key] for r in rows if r.get(key) is not None], dtype=float)


def _mean(a: np.ndarray) -> float | None:
    return float(a.mean()) if a.size else None


def summarise(rows: list[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Any]:
    """The campaign's numbers as plain data, in the order the report shows them.

    ``meta`` is ``campaign.json`` (its ``config``: d1 and d2 for the runs below them); {} will do.
    """
    hot = [r for r in rows if r.get("hot")]
    cold = [r for r in rows if not r.get("hot")]
    detected = sum(r.get("decision") == "radioactive" for r in hot)
    false_alarms = sum(r.get("decision") == "radioactive" for r in cold)
    times = values([r for r in hot if r.get("decision") == "radioactive"], "decided_at_s")
    pct = {f"p{q}": float(np.percentile(times, q)) for q in (10, 50, 90)} if times.size else {}
    cfg = meta.get("config") or {}
    flown = values(rows, "flown_pmd_bound")
    plan = values(rows, "formation_pmd_bound")
    min_ij = values(rows, "min_inter_vehicle_m")
    min_it = values(rows, "min_vehicle_target_m")
    pmd_hot = values(hot, "pmd_bound")
    return {
        "runs": len(rows),
        "hot_runs": len(hot),
        "cold_runs": len(cold),
        "detected": detected,
        "p_detect": detected / len(hot) if hot else None,
        "p_detect_ci95": clopper_pearson(detected, len(hot)) if hot else None,
        "false_alarms": false_alarms,
        "p_false_alarm": false_alarms / len(cold) if cold else None,
        "p_false_alarm_ci95": clopper_pearson(false_alarms, len(cold)) if cold else None,
        "mean_pmd_bound_hot": _mean(pmd_hot),
        "mean_flown_pmd_bound_hot": _mean(values(hot, "flown_pmd_bound")),
        "mean_formation_pmd_bound_hot": _mean(values(hot, "formation_pmd_bound")),
        "max_pfa_bound_cold": float(values(cold, "pfa_bound").max()) if cold else None,
        "decisions": {d: sum(r.get("decision") == d for r in rows)
                      for d in sorted({str(r.get("decision")) for r in rows})},
        "decision_time_hot_s": pct,
        "median_flown_over_plan": (float(np.median(flown / plan)) if flown.size and flown.size == plan.size
                                   and np.all(plan > 0) else None),
        "min_inter_vehicle_m": float(min_ij.min()) if min_ij.size else None,
        "min_vehicle_target_m": float(min_it.min()) if min_it.size else None,
        "runs_below_d1": int(np.sum(min_ij < cfg["d1_m"])) if "d1_m" in cfg and min_ij.size else None,
        "runs_below_d2": int(np.sum(min_it < cfg["d2_m"])) if "d2_m" in cfg and min_it.size else None,
        "contacts": int(sum(int(r.get("contacts") or 0) for r in rows)),
        "runs_with_contacts": int(sum(bool(r.get("contacts")) for r in rows)),
        "sim_time_s": float(sum(r.get("sim_time_s") or 0.0 for r in rows)),
        "wall_time_s": float(sum(r.get("wall_time_s") or 0.0 for r in rows)),
    }
