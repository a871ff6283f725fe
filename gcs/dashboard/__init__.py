"""``gcs dashboard``: a read-only HTTP view of a fleet's Zenoh key space for browsers.

It speaks the Zenoh REST plugin's format (``GET /<keyexpr>``: a JSON array of the latest samples,
or with ``Accept: text/event-stream`` Server-Sent Events), so a page written against it also runs
against ``zenohd --rest-http-port``. A service-side I/O edge like ``gcs.service``: the pure core
never imports it. See ``gcs.dashboard.server``.
"""

from gcs.dashboard.server import Dashboard, DashboardSettings, run_dashboard

__all__ = ["Dashboard", "DashboardSettings", "run_dashboard"]
