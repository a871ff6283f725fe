"""The campaign report: ``report.html`` and its PNGs, from ``runs.jsonl`` and ``campaign.json`` alone.

``render_campaign(dir)`` reads the rows (``gcs.campaign.store.read_rows``), summarises them
(``gcs.campaign.stats.summarise``) and draws:

- ``detection.png``: the detection probability of the hot runs and the false-alarm rate of
  the cold ones, each with its Clopper-Pearson 95 % interval (``scipy.stats.binomtest``,
  exact), against what the bounds promise: ``1 - pmd_bound`` (the station's sequential test
  as it decided), ``1 - flown_pmd_bound`` (eq. 3 on the trajectory flown) and
  ``1 - formation_pmd_bound`` (the static plan), averaged over the hot runs (the average of
  guarantees bounds the average probability); ``pfa_bound`` for the cold ones;
- ``decision_time.png``: when the hot runs decided "radioactive" (seconds since the window
  opened), histogram and empirical CDF with p10, p50 and p90;
- ``flown_vs_plan.png``: the flown trajectory's PMD bound against the static plan's, per run,
  and their ratio;
- ``safety.png``: per run, the closest inter-vehicle distance against d1 and the closest
  vehicle-target distance against d2, and the contacts.

``report.html`` holds the summary table, the plots (embedded) and one line per run.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator, NullFormatter

from gcs.campaign.stats import clopper_pearson, summarise, values
from gcs.campaign.store import CAMPAIGN_FILE, RUNS_FILE, CampaignError, read_rows
from gcs.report.html import figures, page

__all__ = ["PLOT_FILES", "REPORT_FILE", "clopper_pearson", "render_campaign", "summarise"]

REPORT_FILE = "report.html"
PLOT_FILES = ("detection.png", "decision_time.png", "flown_vs_plan.png", "safety.png")

_PNG_META = {"Software": None}
_CAPTIONS = {
    "detection.png": "Detection probability (hot runs) and false-alarm rate (cold runs), Clopper-Pearson "
                     "95 % intervals, against the bounds",
    "decision_time.png": "Decision time of the hot runs decided radioactive: histogram and empirical CDF",
    "flown_vs_plan.png": "PMD bound of the trajectory flown (eq. 3) against the static plan's",
    "safety.png": "Closest approaches per run against d1 and d2; contacts",
}


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, format="png", dpi=110, metadata=_PNG_META)
    return path


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _plot_detection(s: dict[str, Any], path: Path) -> Path:
    fig = Figure(figsize=(8.0, 5.2), layout="constrained")
    ax_d, ax_f = fig.subplots(1, 2)
    if s["hot_runs"]:
        lo, hi = s["p_detect_ci95"]
        p = s["p_detect"]
        ax_d.errorbar([0], [p], yerr=[[p - lo], [hi - p]], fmt="o", color="C0", capsize=8, ms=8,
                      label=f"observed {s['detected']}/{s['hot_runs']}: {p:.2f} [{lo:.2f}, {hi:.2f}]")
        refs = [("1 - pmd_bound (station's, at its decision)", s["mean_pmd_bound_hot"], "C3", "--"),
                ("1 - flown-trajectory bound (eq. 3)", s["mean_flown_pmd_bound_hot"], "C2", "-."),
                ("1 - static plan bound", s["mean_formation_pmd_bound_hot"], "C1", ":")]
        for label, b, color, ls in refs:
            if b is not None:
                ax_d.axhline(1.0 - b, color=color, ls=ls, lw=1.5, label=f"{label}: {1.0 - b:.2f}")
        ax_d.legend(loc="upper center", bbox_to_anchor=(0.5, -0.03), fontsize=7.5)
    else:
        _no_data(ax_d, "no hot runs")
    ax_d.set_xlim(-1, 1)
    ax_d.set_xticks([])
    ax_d.set_ylim(-0.02, 1.02)
    ax_d.set_ylabel("probability of detection P_D")
    ax_d.set_title("Hot runs: detection")
    if s["cold_runs"]:
        lo, hi = s["p_false_alarm_ci95"]
        p = s["p_false_alarm"]
        ax_f.errorbar([0], [p], yerr=[[p - lo], [hi - p]], fmt="o", color="C0", capsize=8, ms=8,
                      label=f"observed {s['false_alarms']}/{s['cold_runs']}: {p:.3f} [{lo:.3f}, {hi:.3f}]")
        if s["max_pfa_bound_cold"] is not None:
            ax_f.axhline(s["max_pfa_bound_cold"], color="C3", ls="--", lw=1.5,
                         label=f"pfa_bound: {s['max_pfa_bound_cold']:.1e}")
        ax_f.set_ylim(-0.02 * max(hi, 0.01), max(1.15 * hi, 2.0 * (s["max_pfa_bound_cold"] or 0), 0.01))
        ax_f.legend(loc="upper center", bbox_to_anchor=(0.5, -0.03), fontsize=7.5)
    else:
        _no_data(ax_f, "no cold runs")
    ax_f.set_xlim(-1, 1)
    ax_f.set_xticks([])
    ax_f.set_ylabel("probability of false alarm P_FA")
    ax_f.set_title("Cold runs: false alarms")
    fig.suptitle("Decisions against the Chernoff bounds (Clopper-Pearson 95 % intervals)", fontsize=10)
    return _save(fig, path)


def _plot_decision_time(rows: list[dict[str, Any]], s: dict[str, Any], deadline_s: float | None,
                        path: Path) -> Path:
    fig = Figure(figsize=(8.0, 4.2), layout="constrained")
    ax_h, ax_e = fig.subplots(1, 2)
    t = np.sort(values([r for r in rows if r.get("hot") and r.get("decision") == "radioactive"],
                        "decided_at_s"))
    if t.size:
        top = max(float(t.max()), deadline_s or 0.0)
        ax_h.hist(t, bins=np.linspace(0.0, top * 1.0001 + 1e-9, min(30, max(5, t.size // 2)) + 1),
                  color="C0", alpha=0.8)
        ecdf = np.concatenate([np.arange(t.size + 1) / t.size, [1.0]])
        ax_e.step(np.concatenate([[0.0], t, [top * 1.05]]), ecdf, where="post", color="C0", lw=1.8,
                  label=f"ECDF, {t.size} run{'s' if t.size > 1 else ''}")
        for (name, v), c in zip(s["decision_time_hot_s"].items(), ("C2", "C3", "C4"), strict=True):
            for ax in (ax_h, ax_e):
                ax.axvline(v, color=c, ls="--", lw=1.2, label=f"{name} = {v:.1f} s" if ax is ax_e else None)
        if deadline_s is not None:
            for ax in (ax_h, ax_e):
                ax.axvline(deadline_s, color="k", ls=":", lw=1.2,
                           label=f"deadline {deadline_s:g} s" if ax is ax_e else None)
        ax_e.legend(loc="lower right", fontsize=8)
        ax_h.set_xlim(0.0, top * 1.05)
        ax_e.set_xlim(0.0, top * 1.05)
    else:
        _no_data(ax_h, "no hot run decided radioactive")
        _no_data(ax_e, "no hot run decided radioactive")
    ax_h.set_xlabel("decision time since the window opened (s)")
    ax_h.set_ylabel("runs")
    ax_h.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax_h.set_title("Histogram")
    ax_e.set_xlabel("decision time since the window opened (s)")
    ax_e.set_ylabel("fraction decided by then")
    ax_e.set_ylim(0.0, 1.02)
    ax_e.set_title("Empirical CDF")
    fig.suptitle("Hot runs decided radioactive: decision time", fontsize=10)
    return _save(fig, path)


def _plot_flown_vs_plan(rows: list[dict[str, Any]], path: Path) -> Path:
    fig = Figure(figsize=(8.0, 4.2), layout="constrained")
    ax_s, ax_r = fig.subplots(1, 2)
    pairs = [(r["formation_pmd_bound"], r["flown_pmd_bound"], bool(r.get("hot"))) for r in rows
             if r.get("formation_pmd_bound") and r.get("flown_pmd_bound")]
    if pairs:
        x = np.array([p[0] for p in pairs])
        y = np.array([p[1] for p in pairs])
        hot = np.array([p[2] for p in pairs])
        for mask, label, c in ((hot, "hot", "C3"), (~hot, "cold", "C0")):
            if mask.any():
                ax_s.scatter(x[mask], y[mask], s=18, color=c, alpha=0.7, label=f"{label} runs")
        lo = min(float(x.min()), float(y.min()))
        hi = max(float(x.max()), float(y.max()), 1.0)
        lo_lim, hi_lim = lo / 1.5, min(hi * 1.5, 1.1)
        ax_s.plot([lo_lim, hi_lim], [lo_lim, hi_lim], color="0.4", ls="--", lw=1, label="flown = plan")
        ax_s.set_xscale("log")
        ax_s.set_yscale("log")
        ax_s.set_xlim(lo_lim, hi_lim)
        ax_s.set_ylim(lo_lim, hi_lim)
        ax_s.legend(loc="lower right", fontsize=8)
        ratio = y / x
        r_lo, r_hi = min(float(ratio.min()), 1.0), max(float(ratio.max()), 1.0)
        if r_hi / r_lo < 10.0:  # within a decade: a linear axis reads better
            pad = 0.05 * max(r_hi - r_lo, 0.1)
            ax_r.hist(ratio, bins=np.linspace(r_lo - pad, r_hi + pad, 25), color="C2", alpha=0.8)
            ax_r.set_xlim(r_lo - pad, r_hi + pad)
            ax_r.set_xlabel("flown bound / plan bound (ratio)")
        else:
            lr = np.log10(ratio)
            span = max(float(lr.max() - lr.min()), 0.2)
            bins = np.logspace(float(lr.min()) - 0.05 * span, float(lr.max()) + 0.05 * span, 21)
            ax_r.hist(ratio, bins=bins, color="C2", alpha=0.8)
            ax_r.set_xscale("log")
            ax_r.xaxis.set_minor_formatter(NullFormatter())
            ax_r.set_xlabel("flown bound / plan bound (ratio, log scale)")
        med = float(np.median(ratio))
        ax_r.axvline(med, color="k", ls="--", lw=1.2, label=f"median {med:.3g}")
        ax_r.axvline(1.0, color="0.4", ls=":", lw=1.2, label="ratio 1")
        # Headroom above the tallest bar, so that the legend covers none.
        ax_r.set_ylim(top=ax_r.get_ylim()[1] * 1.35)
        ax_r.legend(loc="upper right", fontsize=8)
    else:
        _no_data(ax_s, "no run with both bounds")
        _no_data(ax_r, "no run with both bounds")
        ax_r.set_xlabel("flown bound / plan bound (ratio)")
    ax_s.set_xlabel("static plan's PMD bound (formation held for T)")
    ax_s.set_ylabel("flown trajectory's PMD bound (eq. 3)")
    ax_s.set_title("Per run")
    ax_r.set_ylabel("runs")
    ax_r.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax_r.set_title("Ratio")
    fig.suptitle("PMD bound at the deadline: the trajectory flown against the static plan", fontsize=10)
    return _save(fig, path)


def _plot_safety(rows: list[dict[str, Any]], d1: float | None, d2: float | None, path: Path) -> Path:
    fig = Figure(figsize=(8.0, 6.4), layout="constrained")
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True, height_ratios=[1.0, 1.0, 0.6])
    seeds = np.array([int(r["seed"]) for r in rows])
    hot = np.array([bool(r.get("hot")) for r in rows])

    def series(ax: Any, key: str, limit: float | None, name: str) -> None:
        v = np.array([np.nan if r.get(key) is None else float(r[key]) for r in rows])
        for mask, label, c in ((hot, "hot", "C3"), (~hot, "cold", "C0")):
            if mask.any():
                ax.scatter(seeds[mask], v[mask], s=14, color=c, alpha=0.8, label=f"{label} runs")
        if limit is not None:
            ax.axhline(limit, color="k", ls="--", lw=1.2, label=f"{name} = {limit:g} m")
        finite = v[np.isfinite(v)]
        if finite.size:
            low = min(float(finite.min()), limit if limit is not None else float(finite.min()))
            ax.set_ylim(max(0.0, low - 0.2), float(finite.max()) + 0.2)
        ax.legend(loc="upper right", fontsize=7.5, ncols=3)

    series(ax1, "min_inter_vehicle_m", d1, "d1")
    ax1.set_ylabel("closest pair (m)")
    ax1.set_title("Closest inter-vehicle distance while airborne, per run")
    series(ax2, "min_vehicle_target_m", d2, "d2")
    ax2.set_ylabel("closest to target (m)")
    ax2.set_title("Closest vehicle-target distance once in the team, per run")
    contacts = np.array([int(r.get("contacts") or 0) for r in rows])
    ax3.bar(seeds, contacts, color="C1", width=0.8)
    ax3.set_ylim(0, max(1, int(contacts.max()) if contacts.size else 1) * 1.15)
    ax3.set_ylabel("contacts")
    ax3.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax3.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax3.set_xlabel("seed")
    ax3.set_title(f"Contacts (obstacle, geofence, hard touch-down): {int(contacts.sum())} in "
                  f"{int((contacts > 0).sum())} of {len(rows)} runs")
    if not rows:
        _no_data(ax1, "no runs")
    return _save(fig, path)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, tuple | list) and all(isinstance(x, float) for x in v):
        return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"
    if isinstance(v, dict | list):
        return html.escape(json.dumps(v, sort_keys=True))
    return html.escape("—" if v is None else str(v))


_RUN_COLUMNS = ("seed", "hot", "decision", "decided_at_s", "pmd_bound", "flown_pmd_bound",
                "formation_pmd_bound", "min_inter_vehicle_m", "min_vehicle_target_m", "contacts",
                "sim_time_s", "wall_time_s")


def _html(summary: dict[str, Any], meta: dict[str, Any], rows: list[dict[str, Any]],
          images: list[tuple[str, bytes]]) -> str:
    ident = meta.get("identity") or {}
    settings = {"config": meta.get("config_source"), **(meta.get("config") or {}),
                "config_hash": ident.get("config_hash"), "hot_fraction": ident.get("hot_fraction"),
                "draws": ident.get("draw_params"), "max_time_s": ident.get("max_time_s"),
                "created_utc": meta.get("created_utc")}
    srows = "\n".join(f"<tr><th>{html.escape(k)}</th><td>{_cell(v)}</td></tr>" for k, v in summary.items())
    crows = "\n".join(f"<tr><th>{html.escape(k)}</th><td>{_cell(v)}</td></tr>" for k, v in settings.items())
    head = "".join(f"<th>{html.escape(c)}</th>" for c in _RUN_COLUMNS)
    runs = "\n".join("<tr>" + "".join(f"<td>{_cell(r.get(c))}</td>" for c in _RUN_COLUMNS) + "</tr>"
                     for r in rows)
    pd = summary.get("p_detect")
    headline = (f"{summary['runs']} runs, P_D {pd:.2f}" if pd is not None else f"{summary['runs']} runs") + \
        f", {summary['false_alarms']} false alarm(s) in {summary['cold_runs']} cold runs"
    body = f"""<h2>Summary</h2>
<table>
{srows}
</table>
<h2>Campaign</h2>
<table>
{crows}
</table>
<h2>Plots</h2>
{figures(images, _CAPTIONS)}
<h2>Runs</h2>
<table>
<tr>{head}</tr>
{runs}
</table>"""
    return page(f"radswarm campaign: {headline}", body)


def render_campaign(directory: str | Path) -> dict[str, Path]:
    """Write the report (module docstring) into campaign directory ``directory``; the files by name.

    Raises
    ------
    CampaignError
        ``directory`` holds no ``campaign.json`` or a broken ``runs.jsonl``.
    """
    d = Path(directory)
    try:
        meta = json.loads((d / CAMPAIGN_FILE).read_text())
    except FileNotFoundError:
        raise CampaignError(f"{d}: no {CAMPAIGN_FILE}; not a campaign directory") from None
    except (OSError, ValueError) as exc:
        raise CampaignError(f"{d / CAMPAIGN_FILE}: unreadable ({exc})") from None
    by_seed = {int(r["seed"]): r for r in read_rows(d / RUNS_FILE)}
    rows = [by_seed[s] for s in sorted(by_seed)]
    cfg = meta.get("config") or {}
    summary = summarise(rows, meta)
    deadline = cfg.get("deadline_s")
    paths = {
        "detection.png": _plot_detection(summary, d / "detection.png"),
        "decision_time.png": _plot_decision_time(rows, summary, deadline, d / "decision_time.png"),
        "flown_vs_plan.png": _plot_flown_vs_plan(rows, d / "flown_vs_plan.png"),
        "safety.png": _plot_safety(rows, cfg.get("d1_m"), cfg.get("d2_m"), d / "safety.png"),
    }
    images = [(n, p.read_bytes()) for n, p in paths.items()]
    (d / REPORT_FILE).write_text(_html(summary, meta, rows, images), encoding="utf-8")
    (d / "summary.json").write_text(json.dumps(_json_safe(summary), indent=2) + "\n")
    paths[REPORT_FILE] = d / REPORT_FILE
    paths["summary.json"] = d / "summary.json"
    return paths


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    return v
