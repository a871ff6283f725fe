"""The dashboard's HTTP server: the fleet's latest samples and a live stream, as the Zenoh REST plugin.

One read-only Zenoh session subscribes to ``radswarm/<fleet>/**`` (and the liveliness tokens
``alive/<node>``); every sample becomes one object in the REST plugin's format (``rest_sample``)
and goes to

- every open event stream whose key expression intersects the sample's key
  (``GET /<keyexpr>`` with ``Accept: text/event-stream``): ``event: PUT`` or ``DELETE``, then
  ``data: {"key", "value", "encoding", "timestamp"}``;
- the snapshot, the latest sample per key (``GET /<keyexpr>`` otherwise): a JSON array.

A stream writes from its own bounded queue: a client that reads slowly loses its oldest events
(counted, and told so in an SSE comment line, which ``EventSource`` ignores) and never holds up
the others or the subscriber. The server never publishes.

Beside the key space it serves the page (``GET /`` and ``GET /static/<file>``, ES modules), the
world the fleet flies in (``GET /scenario.json``: ``scenario_view``; 404 when not configured,
and the page fits its view to the data, as it must against a real ``zenohd``), and, when it
replays a recorded run instead of subscribing (``DashboardSettings.recording``,
``gcs.dashboard.replay``), the recording's span (``GET /replay.json``, 404 when live). A replay
opens no Zenoh session; its streams take ``?t=<s>&speed=<x>`` (``gcs.dashboard.replay``).
"""

from __future__ import annotations

import asyncio
import base64
import collections
import contextlib
import importlib.resources
import json
import logging
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgspec
import zenoh
from aiohttp import web

from gcs.dashboard.replay import MAX_SPEED, Recording
from protocol.session import TlsFiles, open_session, session_config
from protocol.topics import FleetKeys
from protocol.world import Scenario

__all__ = [
    "Dashboard",
    "DashboardSettings",
    "Hub",
    "KeyExprError",
    "parse_key_expr",
    "rest_sample",
    "scenario_view",
    "sse_event",
]

log = logging.getLogger(__name__)

QUEUE_EVENTS = 512
"""Events a stream holds for its client before it drops the oldest."""
KEEPALIVE_S = 15.0
"""Idle time after which a stream writes an SSE comment (finds closed connections, keeps proxies open)."""

_STATIC_RE = re.compile(r"^[a-z0-9_-]+\.(js|css)$")
_CONTENT_TYPES = {"js": "text/javascript", "css": "text/css"}
_CATCH_UP_CHUNK = 256  # events a replay's catch-up writes at once
_JSON_ENCODINGS = ("application/json", "text/json")
_TEXT_ENCODINGS = ("text/plain", "zenoh/string")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _payload_value(payload: bytes, encoding: str) -> Any:
    """``payload`` as the REST plugin shows it: JSON decoded, text as a string, anything else base64."""
    if not payload:
        return None
    b64 = base64.b64encode(payload).decode("ascii")
    if encoding in _JSON_ENCODINGS:
        try:
            return json.loads(payload, parse_constant=_reject_constant)
        except (ValueError, RecursionError):
            return b64
    if encoding in _TEXT_ENCODINGS:
        try:
            return payload.decode("utf-8")
        except UnicodeDecodeError:
            return b64
    return b64


def rest_sample(key: str, payload: bytes, encoding: str, timestamp: str | None) -> dict[str, Any]:
    """One sample as the Zenoh REST plugin's JSON object: ``key``, ``value``, ``encoding``, ``timestamp``.

    ``value`` is the decoded JSON for ``application/json`` and ``text/json`` (base64 of the bytes
    if they do not parse), a string for ``text/plain`` and ``zenoh/string``, base64 otherwise,
    and null for an empty payload (a liveliness token).
    """
    return {"key": key, "value": _payload_value(payload, encoding), "encoding": encoding,
            "timestamp": timestamp}


def sse_event(kind: str, obj: dict[str, Any]) -> bytes:
    """One Server-Sent Event: ``event: <kind>`` and one ``data:`` line of compact JSON."""
    data = json.dumps(obj, separators=(",", ":"), ensure_ascii=False)
    return f"event: {kind}\ndata: {data}\n\n".encode()


def scenario_view(scenario: Scenario, d1_m: float, d2_m: float) -> dict[str, Any]:
    """What ``GET /scenario.json`` answers: the world's geometry and the separations the rings show.

    Parameters
    ----------
    scenario : Scenario
        The world the fleet flies in (``protocol.world``).
    d1_m, d2_m : float
        The inter-vehicle and vehicle-target separations (``safety.d1_m``, ``safety.d2_m``).

    Returns
    -------
    dict
        ``name``, ``workspace`` (``min``, ``max``), ``obstacles`` (each with its ``kind``),
        ``spawns``, ``d1_m``, ``d2_m``: ENU metres, plain JSON.
    """
    return {"name": scenario.name, "workspace": msgspec.to_builtins(scenario.workspace),
            "obstacles": msgspec.to_builtins(scenario.obstacles),
            "spawns": msgspec.to_builtins(scenario.spawns), "d1_m": d1_m, "d2_m": d2_m}


class KeyExprError(ValueError):
    """A requested key expression that does not parse or is not under the fleet's prefix."""


def parse_key_expr(expr: str, fleet_prefix: str) -> zenoh.KeyExpr:
    """``expr`` as a key expression inside ``<fleet_prefix>/**``, or ``KeyExprError`` saying why not."""
    if len(expr) > 1024:
        raise KeyExprError("key expression longer than 1024 characters")
    try:
        ke = zenoh.KeyExpr(expr)
    except Exception as exc:
        why = re.sub(r" at /\S+:\d+\.?$", "", str(exc))  # drop the Rust source location
        raise KeyExprError(f"{why} (a key expression such as {fleet_prefix}/**)") from None
    if not zenoh.KeyExpr(f"{fleet_prefix}/**").includes(ke):
        raise KeyExprError(f"key expression {expr!r} is outside this dashboard's fleet: "
                         f"expected {fleet_prefix}/**, or a key expression under it")
    return ke


@dataclass(eq=False)  # hashed by identity: a set member
class _Stream:
    """One client's event stream: its key expression and a bounded queue of encoded events."""

    key_expr: zenoh.KeyExpr
    queue: collections.deque[bytes] = field(default_factory=lambda: collections.deque(maxlen=QUEUE_EVENTS))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    dropped: int = 0
    reported: int = 0
    closed: bool = False


class Hub:
    """The latest sample per key and the open streams; used on the event loop's thread only.

    ``feed`` takes a sample from any thread (Zenoh's callbacks) and hands it to the loop.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, queue_events: int = QUEUE_EVENTS) -> None:
        self._loop = loop
        self._queue_events = queue_events
        self.latest: dict[str, dict[str, Any]] = {}
        self.streams: set[_Stream] = set()
        self.samples = 0
        self.dropped = 0

    # -- from Zenoh's threads
    def feed(self, sample: zenoh.Sample) -> None:
        """Convert ``sample`` here (off the loop) and publish it on the loop; never raises."""
        try:
            kind = "DELETE" if sample.kind == zenoh.SampleKind.DELETE else "PUT"
            ts = sample.timestamp
            obj = rest_sample(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding),
                              None if ts is None else str(ts))
            self._loop.call_soon_threadsafe(self.publish, kind, obj)
        except RuntimeError:  # the loop is closed: shutting down
            pass
        except Exception:
            log.exception("dashboard: sample on %s dropped", getattr(sample, "key_expr", "?"))

    # -- on the loop
    def publish(self, kind: str, obj: dict[str, Any]) -> None:
        """Record ``obj`` as its key's latest (or forget the key on DELETE) and queue it to the streams."""
        key = obj["key"]
        self.samples += 1
        if kind == "DELETE":
            self.latest.pop(key, None)
        else:
            self.latest[key] = obj
        if not self.streams:
            return
        ke = zenoh.KeyExpr(key)
        event = sse_event(kind, obj)
        for s in self.streams:
            if s.key_expr.intersects(ke):
                if len(s.queue) == s.queue.maxlen:
                    s.dropped += 1
                    self.dropped += 1
                s.queue.append(event)
                s.wake.set()

    def snapshot(self, key_expr: zenoh.KeyExpr) -> list[dict[str, Any]]:
        """The latest sample of every key ``key_expr`` intersects, sorted by key."""
        return [obj for key, obj in sorted(self.latest.items()) if key_expr.intersects(zenoh.KeyExpr(key))]

    def open_stream(self, key_expr: zenoh.KeyExpr) -> _Stream:
        """A new stream of the events ``key_expr`` intersects."""
        s = _Stream(key_expr, collections.deque(maxlen=self._queue_events))
        self.streams.add(s)
        return s

    def close_stream(self, s: _Stream) -> None:
        """Forget ``s``."""
        self.streams.discard(s)

    def close_all(self) -> None:
        """End every stream (shutdown)."""
        for s in self.streams:
            s.closed = True
            s.wake.set()


@dataclass(frozen=True)
class DashboardSettings:
    """What the dashboard serves and where it reads it.

    Attributes
    ----------
    fleet : str
        The fleet whose ``radswarm/<fleet>/**`` is served.
    connect : sequence of str
        Zenoh endpoints (the fleet router).
    tls : TlsFiles or None
        A viewer's credentials (``viewer-<name>``) for ``tls/`` endpoints.
    host, port : str, int
        The HTTP address; port 0 picks a free one.
    queue_events : int
        Per-stream queue length.
    scenario : dict or None
        What ``GET /scenario.json`` answers (``scenario_view``); None: 404.
    recording : Recording or None
        Replay this recording instead of subscribing (no Zenoh session; ``connect`` unused).
    speed : float
        A replay stream's pace, times the recorded one, when its URL does not say.
    """

    fleet: str
    connect: Sequence[str]
    tls: TlsFiles | None = None
    host: str = "127.0.0.1"
    port: int = 7480
    queue_events: int = QUEUE_EVENTS
    scenario: dict[str, Any] | None = None
    recording: Recording | None = None
    speed: float = 1.0


class Dashboard:
    """The HTTP server and its Zenoh session; ``await start()``, then ``await stop()``."""

    def __init__(self, settings: DashboardSettings) -> None:
        self.settings = settings
        self.keys = FleetKeys(settings.fleet)
        self.hub: Hub | None = None
        self._runner: web.AppRunner | None = None
        self._session_cm: Any = None
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self.address: tuple[str, int] | None = None
        rec = settings.recording
        self._encoded = [] if rec is None else [sse_event(ev.kind, ev.obj) for ev in rec.events]

    # -- HTTP
    def app(self) -> web.Application:
        """The aiohttp application: the page, its files, the world, the replay's span, the key space."""
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/scenario.json", self._scenario)
        app.router.add_get("/replay.json", self._replay_info)
        app.router.add_get("/{key_expr:.+}", self._key_expr)
        return app

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        m = _STATIC_RE.match(name)
        res = importlib.resources.files("gcs.dashboard").joinpath("static", name)
        if m is None or not res.is_file():
            return web.Response(status=404, text=f"error: no page file {name!r}\n")
        return web.Response(text=res.read_text("utf-8"), content_type=_CONTENT_TYPES[m.group(1)],
                            headers={"Cache-Control": "no-cache"})

    async def _scenario(self, request: web.Request) -> web.Response:
        if self.settings.scenario is None:
            return web.Response(status=404, text="error: this dashboard was started without a world\n")
        return web.json_response(self.settings.scenario)

    async def _replay_info(self, request: web.Request) -> web.Response:
        rec = self.settings.recording
        if rec is None:
            return web.Response(status=404, text="error: this dashboard is live, not a replay\n")
        return web.json_response({**rec.summary(), "speed": self.settings.speed})

    async def _index(self, request: web.Request) -> web.Response:
        page = importlib.resources.files("gcs.dashboard").joinpath("static/index.html").read_text("utf-8")
        page = page.replace("{{FLEET_PREFIX}}", self.keys.prefix)
        return web.Response(text=page, content_type="text/html", headers={"Cache-Control": "no-cache"})

    async def _key_expr(self, request: web.Request) -> web.StreamResponse:
        assert self.hub is not None
        try:
            ke = parse_key_expr(request.match_info["key_expr"], self.keys.prefix)
        except KeyExprError as exc:
            return web.Response(status=400, text=f"error: {exc}\n")
        streaming = "text/event-stream" in request.headers.get("Accept", "")
        rec = self.settings.recording
        if rec is not None:
            try:
                offset, speed = self._replay_query(request)
            except ValueError as exc:
                return web.Response(status=400, text=f"error: {exc}\n")
            if streaming:
                return await self._replay_stream(request, ke, offset or 0.0, speed)
            samples = rec.snapshot(ke, offset)
        elif streaming:
            return await self._stream(request, ke)
        else:
            samples = self.hub.snapshot(ke)
        return web.json_response(samples,
                                 dumps=lambda o: json.dumps(o, separators=(",", ":"), ensure_ascii=False))

    def _replay_query(self, request: web.Request) -> tuple[float | None, float]:
        """A replay request's ``t`` (s into the run, None if absent) and ``speed``, or ``ValueError``."""
        q = request.query
        try:
            offset = float(q["t"]) if "t" in q else None
            speed = float(q["speed"]) if "speed" in q else self.settings.speed
        except ValueError:
            raise ValueError("t and speed must be numbers (?t=<seconds into the run>&speed=<x>)") from None
        if offset is not None and not (math.isfinite(offset) and offset >= 0):
            raise ValueError(f"t = {q['t']}: must be a finite number of seconds >= 0")
        if not (math.isfinite(speed) and 0 < speed <= MAX_SPEED):
            raise ValueError(f"speed = {speed}: must be above 0 and at most {MAX_SPEED:g}")
        return offset, speed

    async def _replay_stream(self, request: web.Request, ke: zenoh.KeyExpr, offset: float,
                             speed: float) -> web.StreamResponse:
        """Everything before ``offset`` at once, the rest at ``speed``, then keep-alives until closed."""
        assert self.hub is not None and self.settings.recording is not None
        rec = self.settings.recording
        events, encoded = rec.events, self._encoded
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache",
                                           "X-Accel-Buffering": "no"})
        # Registered as a stream only so that shutdown (close_all) ends it; the hub never fills it.
        stream = self.hub.open_stream(ke)
        loop = asyncio.get_running_loop()
        try:
            await resp.prepare(request)
            i, n = 0, rec.index_at(offset)
            while i < n and not stream.closed:
                j = min(i + _CATCH_UP_CHUNK, n)
                chunk = b"".join(encoded[k] for k in range(i, j) if ke.intersects(events[k].key_expr))
                if chunk:
                    await resp.write(chunk)
                i = j
            wall0, rec0 = loop.time(), rec.start + offset
            while not stream.closed:
                due = loop.time()
                chunk = b""
                while i < len(events) and wall0 + (events[i].t - rec0) / speed <= due:
                    if ke.intersects(events[i].key_expr):
                        chunk += encoded[i]
                    i += 1
                wait = KEEPALIVE_S if i >= len(events) else min(
                    KEEPALIVE_S, wall0 + (events[i].t - rec0) / speed - loop.time())
                if chunk:
                    await resp.write(chunk)
                elif wait >= KEEPALIVE_S:
                    await resp.write(b": keep-alive\n\n")
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stream.wake.wait(), max(wait, 0.0))
        except ConnectionResetError:  # the client went away: a seek, a pause, a closed tab
            pass
        finally:
            self.hub.close_stream(stream)
        return resp

    async def _stream(self, request: web.Request, ke: zenoh.KeyExpr) -> web.StreamResponse:
        assert self.hub is not None
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache",
                                           "X-Accel-Buffering": "no"})
        stream = self.hub.open_stream(ke)
        try:
            await resp.prepare(request)
            while not stream.closed:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stream.wake.wait(), KEEPALIVE_S)
                stream.wake.clear()
                if stream.closed:
                    break
                chunk = b""
                if stream.dropped > stream.reported:
                    # A comment line: EventSource ignores it; a curl user sees the loss.
                    chunk += f": dropped {stream.dropped - stream.reported} events\n\n".encode()
                    stream.reported = stream.dropped
                while stream.queue:
                    chunk += stream.queue.popleft()
                await resp.write(chunk or b": keep-alive\n\n")
        except ConnectionResetError:  # the client went away
            pass
        finally:
            self.hub.close_stream(stream)
            if stream.dropped:
                log.info("dashboard: a stream of %s closed, %d events dropped", ke, stream.dropped)
        return resp

    # -- life cycle
    async def start(self) -> tuple[str, int]:
        """Listen on HTTP, then open the Zenoh session (in a thread) and subscribe; the bound address.

        A replay (``settings.recording``) opens no session.
        """
        loop = asyncio.get_running_loop()
        self.hub = Hub(loop, self.settings.queue_events)
        self._runner = web.AppRunner(self.app(), shutdown_timeout=2.0, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.settings.host, self.settings.port)
        await site.start()
        sock = site._server.sockets[0]  # type: ignore[union-attr]
        self.address = sock.getsockname()[:2]
        if self.settings.recording is None:
            await asyncio.to_thread(self._open_zenoh)
        return self.address

    def _open_zenoh(self) -> None:
        assert self.hub is not None
        cfg = session_config("client", connect=self.settings.connect, tls=self.settings.tls)
        self._session_cm = open_session(cfg)
        self._session = self._session_cm.__enter__()
        feed: Callable[[zenoh.Sample], None] = self.hub.feed
        self._declared.append(self._session.declare_subscriber(self.keys.everything, feed))
        self._declared.append(self._session.liveliness().declare_subscriber(
            self.keys.alive(), feed, history=True))

    async def stop(self) -> None:
        """End the streams, stop HTTP, close the Zenoh session."""
        if self.hub is not None:
            self.hub.close_all()
        if self._runner is not None:
            await self._runner.cleanup()
        if self._session_cm is not None:
            cm, self._session_cm = self._session_cm, None
            await asyncio.to_thread(cm.__exit__, None, None, None)


async def run_dashboard(settings: DashboardSettings, stop: asyncio.Event,
                        on_ready: Callable[[tuple[str, int]], None] | None = None) -> None:
    """Serve until ``stop`` is set."""
    dash = Dashboard(settings)
    try:
        address = await dash.start()
        if on_ready is not None:
            on_ready(address)
        await stop.wait()
    finally:
        await dash.stop()
