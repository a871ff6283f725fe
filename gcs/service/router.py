"""The fleet's Zenoh router, run from Python: mutual TLS and the fleet's access control.

``gcs router FILE`` runs it on a field host where no ``zenohd`` is installed, and ``gcs demo``
embeds the same router. Its configuration comes from ``protocol.access.router_config``, made
from the deployment file, so the access control names exactly the deployment's team
(docs/architecture.md, "Zenoh key space"). Every session that joins or leaves is logged with
its Zenoh id and kind, so an operator sees a node drop out as it happens.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from gcs.config import DeploymentConfig
from protocol.access import router_config

__all__ = ["RouterFiles", "RouterSettings", "deployment_router_config", "open_router", "run_router"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RouterFiles:
    """The router's own certificate and key (``gcs certs issue DIR router``), PEM paths."""

    cert: Path
    key: Path


@dataclass(frozen=True)
class RouterSettings:
    """Where the router listens and who may read without a certificate.

    Attributes
    ----------
    listen : tuple of str
        ``tls/HOST:PORT`` endpoints for the fleet.
    plain : tuple of str
        ``tcp/HOST:PORT`` endpoints for unauthenticated read-only dashboards; each must be on
        an interface named in ``plain_interfaces``.
    plain_interfaces : tuple of str
        Network interfaces whose plain clients may subscribe (and publish nothing).
    viewers : tuple of str
        Known ``viewer-<name>`` common names (read-only).
    """

    listen: tuple[str, ...] = ("tls/0.0.0.0:7447",)
    plain: tuple[str, ...] = ()
    plain_interfaces: tuple[str, ...] = ("lo",)
    viewers: tuple[str, ...] = field(default_factory=tuple)


def deployment_router_config(cfg: DeploymentConfig, settings: RouterSettings,
                             files: RouterFiles | None = None) -> dict[str, Any]:
    """The router configuration of ``cfg``'s fleet (``zenohd -c`` JSON5, or ``open_router``).

    Raises
    ------
    ValueError
        When the deployment has no fleet CA (``zenoh.ca``), or an endpoint has the wrong protocol.
    """
    if cfg.zenoh.ca is None:
        raise ValueError("the router needs the fleet's credentials: set zenoh.ca, zenoh.cert and zenoh.key "
                         "in the deployment file (gcs certs init DIR; gcs certs issue DIR router)")
    ca_dir = Path(cfg.zenoh.ca).parent
    files = files or RouterFiles(cert=ca_dir / "router.pem", key=ca_dir / "router.key")
    for ep in settings.listen:
        if not ep.startswith("tls/"):
            raise ValueError(f"router listen endpoint {ep!r}: the fleet's endpoints are tls/HOST:PORT")
    for ep in settings.plain:
        if not ep.startswith("tcp/"):
            raise ValueError(f"plain endpoint {ep!r}: expected tcp/HOST:PORT")
    return router_config(cfg.fleet, cfg.sysids, listen=[*settings.listen, *settings.plain], ca=cfg.zenoh.ca,
                         cert=str(files.cert), key=str(files.key), viewers=settings.viewers,
                         plain_interfaces=settings.plain_interfaces if settings.plain else ())


def open_router(config: dict[str, Any]) -> zenoh.Session:
    """Open a router-mode session with ``config`` (a ``router_config`` dict); the caller closes it."""
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def _log_transports(session: zenoh.Session) -> Any:
    def on_event(event: Any) -> None:
        transport = event.transport
        verb = "joined" if event.kind == zenoh.SampleKind.PUT else "left"
        log.info("%s %s: %s", str(transport.whatami).split(".")[-1].lower(), transport.zid, verb)

    return session.info.declare_transport_events_listener(on_event, history=False)


def run_router(config: dict[str, Any], stop: threading.Event) -> None:
    """Run the router until ``stop`` is set, logging every session that joins or leaves."""
    session = open_router(config)
    try:
        listener = _log_transports(session)
        subjects = [s["id"] for s in config["access_control"]["subjects"]]
        log.info("router listening on %s; access control on (default deny), subjects %s",
                 ", ".join(config["listen"]["endpoints"]), ", ".join(subjects))
        stop.wait()
        listener.undeclare()
    finally:
        session.close()
