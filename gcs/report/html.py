"""The report page: ``report.html``, the summary tables and the plots in one self-contained file.

The PNGs are embedded as base64 data URIs, so the page needs no external assets.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["REPORT_FILE", "figures", "page", "render_html"]

REPORT_FILE = "report.html"


_CAPTIONS = {
    "top_view.png": "Fig. 5: target and vehicle trajectories (x-y, ENU m), obstacles and geofence",
    "inter_vehicle.png": "Fig. 6a: inter-vehicle distances against d1",
    "vehicle_target.png": "Fig. 6b: vehicle-target distances against d2",
    "navigation.png": "Fig. 6c: navigation-function values",
    "detection.png": "LRT statistic against threshold (shaded: no finite threshold yet); PFA and PMD bounds, "
                     "and the PMD bound projected for the deadline; decision time",
}


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) >= 1e6 else f"{v:.6g}"
    if isinstance(v, (dict, list)):
        return html.escape(json.dumps(v, sort_keys=True))
    return html.escape("—" if v is None else str(v))


_STYLE = """body { font-family: sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin-bottom: 1.5em; }
th, td { border: 1px solid #ccc; padding: 2px 8px; text-align: left; font-size: 90%; }
figure { display: inline-block; margin: 0.5em; }
img { max-width: 100%; }"""


def page(title: str, body: str) -> str:
    """A self-contained HTML page: ``title`` (plain text, escaped here) as title and heading, ``body``."""
    t = html.escape(title)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{t}</title>\n'
            f"<style>\n{_STYLE}\n</style>\n</head>\n<body>\n<h1>{t}</h1>\n{body}\n</body>\n</html>\n")


def figures(images: Sequence[tuple[str, bytes]], captions: Mapping[str, str]) -> str:
    """The PNGs as figures with base64 data URIs (no external assets), captioned by file name."""
    return "\n".join(
        f'<figure><img alt="{html.escape(name)}" src="data:image/png;base64,'
        f'{base64.b64encode(png).decode("ascii")}"><figcaption>{html.escape(captions.get(name, name))}'
        '</figcaption></figure>'
        for name, png in images)


def render_html(summary: Mapping[str, Any], images: Sequence[tuple[str, bytes]]) -> str:
    """One self-contained page: the summary tables and the PNGs as base64 data URIs (no external assets)."""
    decision = summary.get("decision", "none")
    headline = {"radioactive": "decided: RADIOACTIVE", "not_radioactive": "decided: not radioactive",
                "inconclusive": f"inconclusive: {summary.get('decision_reason') or 'no guarantee'}"}.get(
        decision, "no decision")
    scalars = [(k, v) for k, v in summary.items() if k not in ("vehicles", "warnings")]
    rows = "\n".join(f"<tr><th>{html.escape(k)}</th><td>{_cell(v)}</td></tr>" for k, v in scalars)
    veh = summary.get("vehicles") or {}
    cols = sorted({c for entry in veh.values() for c in entry})
    vrows = "\n".join(
        "<tr><th>" + html.escape(s) + "</th>" + "".join(f"<td>{_cell(e.get(c))}</td>" for c in cols) + "</tr>"
        for s, e in veh.items())
    vhead = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    warns = "".join(f"<li>{html.escape(str(w))}</li>" for w in summary.get("warnings") or [])
    body = f"""<h2>Summary</h2>
<table>
{rows}
</table>
<h2>Vehicles</h2>
<table>
<tr><th>sysid</th>{vhead}</tr>
{vrows}
</table>
<h2>Warnings</h2>
<ul>{warns or "<li>none</li>"}</ul>
<h2>Plots</h2>
{figures(images, _CAPTIONS)}"""
    return page(f"radswarm run: {headline}", body)
