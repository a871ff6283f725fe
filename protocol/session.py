"""Zenoh sessions of radswarm nodes, and subscriber callbacks that never raise.

Every node opens its session through ``open_session`` with a configuration from
``session_config`` (explicit endpoints, multicast scouting off;
docs/architecture.md, "Zenoh key space"). ``safe_handler`` decodes a payload of
``protocol.topics`` and keeps every exception out of Zenoh's thread.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import msgspec
import zenoh

from protocol.topics import DEFAULT_ROUTER, DecodeError, P, decode

__all__ = ["Mode", "TlsFiles", "open_session", "safe_handler", "session_config"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TlsFiles:
    """A node's mutual-TLS files (PEM paths): the fleet CA, its certificate and its private key.

    A client or peer presents ``cert`` to the router and trusts only routers whose certificate
    ``ca`` signed (``protocol.credentials`` makes them, ``gcs certs``). The router's own files go
    in its configuration (``protocol.access.router_config``).
    """

    ca: str
    cert: str
    key: str


def safe_handler(
    kind: type[P],
    on_payload: Callable[[str, P], None],
    on_error: Callable[[str, DecodeError | BaseException], None] | None = None,
) -> Callable[[zenoh.Sample], None]:
    """A Zenoh subscriber callback that decodes ``kind`` and never lets an exception escape.

    Decode failures and exceptions raised by ``on_payload`` go to ``on_error``
    (default: logged as warnings), with the sample's key.
    """

    def report(key: str, err: DecodeError | BaseException) -> None:
        if on_error is not None:
            try:
                on_error(key, err)
                return
            except Exception:
                log.exception("error handler for %s failed", key)
        log.warning("%s: %s", key, err)

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            result = decode(sample.payload.to_bytes(), kind)
            if isinstance(result, DecodeError):
                report(key, result)
            else:
                on_payload(key, result)
        except Exception as exc:
            report(key, exc)

    return callback


# --------------------------------------------------------------------------- sessions

Mode = Literal["router", "peer", "client"]


def session_config(
    mode: Mode = "client",
    *,
    connect: Sequence[str] = (DEFAULT_ROUTER,),
    listen: Sequence[str] = (),
    tls: TlsFiles | None = None,
) -> zenoh.Config:
    """An explicit Zenoh configuration: given endpoints, multicast scouting off.

    ``router`` is the embedded router (``gcs demo``): give it ``listen``. Nodes
    are ``client`` (or ``peer``) and ``connect`` to the router; clients retry
    the connection for ever, so they come back when the router does. With ``tls`` the node
    authenticates itself by certificate on ``tls/`` endpoints, and verifies the router's.
    """
    if mode not in ("router", "peer", "client"):
        raise ValueError(f"zenoh mode {mode!r}: expected router, peer or client")
    for ep in (*connect, *listen):
        if not re.match(r"^(tcp|udp|tls|quic|unixsock-stream)/.+", ep):
            raise ValueError(f"zenoh endpoint {ep!r} does not parse; expected e.g. tcp/HOST:PORT")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", msgspec.json.encode(mode).decode())
    cfg.insert_json5("connect/endpoints", msgspec.json.encode(list(connect)).decode())
    cfg.insert_json5("listen/endpoints", msgspec.json.encode(list(listen)).decode())
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/delay", "0")
    if tls is not None:
        cfg.insert_json5("transport/link/tls", msgspec.json.encode({
            "root_ca_certificate": tls.ca, "connect_certificate": tls.cert, "connect_private_key": tls.key,
            "enable_mtls": True, "verify_name_on_connect": True,
        }).decode())
    if mode != "router":
        # Wait for ever for the router at start-up and after it goes away,
        # instead of failing to open.
        cfg.insert_json5("connect/timeout_ms", "-1")
        cfg.insert_json5("connect/exit_on_failure", "false")
    return cfg


@contextmanager
def open_session(config: zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and always close it.

    A process that keeps a session with a callback subscriber open never exits,
    so every session in radswarm goes through this.
    """
    session = zenoh.open(config)
    try:
        yield session
    finally:
        session.close()
