"""The relay's I/O edge: UDP and TCP links on one asyncio event loop, impaired by the pure core.

Every link has two sides: A, where the relay listens, and B, the target it forwards to.

- **UDP**: the relay binds A and forwards each datagram from A to B from a socket of its own,
  connected to B (so only B's datagrams come back on it). Datagrams from B go to the last
  address that sent to A: one client per link, as pymavlink's ``udpin`` and PX4 answer.
- **TCP**: the relay accepts on A and opens one connection to B per accepted connection; the
  chunks read on either side are impaired (``core.plan_chunk``) and written to the other side
  in order. An end's EOF is passed on (half-close) once the chunks before it are written. Each
  direction holds at most ``QUEUE_HIGH_BYTES`` in its queue; beyond it (or when the far end
  does not read) the relay stops reading that direction's source, so a stall backs up into the
  sender as it would on a real link. A failed connection to B closes the accepted one.
- **TCP outages** (``down``), in one of two modes: ``stall`` (default) holds a down
  direction's chunks until the link is back, then sends them in order (connections survive, as
  TCP's retransmissions would keep them alive through a short outage); ``close`` closes every
  connection of the link (both directions: a TCP connection cannot lose only one) when an
  outage in either direction begins, discarding what was queued (counted ``dropped``), and
  closes connections accepted during the outage at once.

Time ``t`` (the scenario's clock) is ``loop.time() - t0`` with ``t0`` taken when the relay
starts binding its sockets; the event loop's clock is ``time.monotonic()``, so another process
on the same machine can put the scenario's instants on its own clock (the ``ready`` line gives
``t0_monotonic``). Sends due later wait in the event loop's timer heap.

Output, one JSON object per line on ``out``: ``{"event": "ready", ...}`` once every socket is
bound (with the addresses actually bound: a listen port of 0 takes a free one), ``{"event":
"stats", ...}`` every ``stats_every`` s and a last one with ``"final": true`` when the relay
stops. Counters, per link and direction: ``packets_in``/``bytes_in`` (read from the source),
``packets_out``/``bytes_out`` (written to the destination, duplicates included), ``dropped``,
``duplicated``, ``corrupted``, ``reordered``, ``retransmitted`` (TCP), ``delayed`` (sent later
than read) and ``errors`` (sends refused by a full socket buffer, ICMP errors such as port
unreachable, failed connections to B).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import signal
import socket
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TextIO

from radswarm_tools.impair.core import DIRECTIONS, Direction, Impairer, Verdict
from radswarm_tools.impair.scenario import Schedule

__all__ = ["QUEUE_HIGH_BYTES", "Counters", "LinkSpec", "RelayError", "serve"]

log = logging.getLogger(__name__)

QUEUE_HIGH_BYTES = 1 << 20
"""A TCP direction's queue above this many bytes stops reading its source, until below a quarter."""

_SOCKET_BUFFER_BYTES = 4 << 20  # UDP bursts at 10k datagrams/s overflow the default (~200 kB) buffers


class RelayError(RuntimeError):
    """The relay cannot start: a socket that does not bind, a host that does not resolve."""


@dataclass(frozen=True)
class LinkSpec:
    """One link of the relay.

    Attributes
    ----------
    name : str
        The link's name (scenario files refer to it).
    kind : {"udp", "tcp"}
        Transport.
    listen : tuple of (str, int)
        Side A: the host and port the relay listens on (port 0: any free port).
    target : tuple of (str, int)
        Side B: the host and port it forwards to.
    """

    name: str
    kind: Literal["udp", "tcp"]
    listen: tuple[str, int]
    target: tuple[str, int]


def _family(host: str) -> socket.AddressFamily:
    # Resolve names as IPv4 unless the host is an IPv6 literal: "localhost" may resolve to ::1
    # first, where a MAVLink peer bound to 127.0.0.1 would never see the datagrams.
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def _show(addr: tuple[Any, ...]) -> str:
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


@dataclass(slots=True)
class Counters:
    """Traffic of one link direction (see the module docstring for each counter)."""

    packets_in: int = 0
    bytes_in: int = 0
    packets_out: int = 0
    bytes_out: int = 0
    dropped: int = 0
    duplicated: int = 0
    corrupted: int = 0
    reordered: int = 0
    retransmitted: int = 0
    delayed: int = 0
    errors: int = 0

    def arrived(self, n_bytes: int, v: Verdict) -> None:
        """Count a packet of ``n_bytes`` read from the source and what the core decided for it."""
        self.packets_in += 1
        self.bytes_in += n_bytes
        self.dropped += v.dropped
        self.duplicated += v.duplicated
        self.corrupted += v.corrupted
        self.reordered += v.reordered
        self.retransmitted += v.retransmitted
        self.delayed += v.delayed

    def sent(self, n_bytes: int) -> None:
        """Count a packet of ``n_bytes`` written to the destination."""
        self.packets_out += 1
        self.bytes_out += n_bytes


class _Clock:
    """The scenario's clock on the event loop's: ``now()`` is s since ``t0``."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.t0 = loop.time()

    def now(self) -> float:
        return self.loop.time() - self.t0

    def call_at(self, t: float, fn: Callable[..., object], *args: Any) -> None:
        """Run ``fn(*args)`` at scenario time ``t``: now if it is due, else from the timer heap."""
        if t <= self.now():
            fn(*args)
        else:
            self.loop.call_at(self.t0 + t, fn, *args)


class _Link:
    """What UDP and TCP links share: a name, two impairers, two counters."""

    def __init__(self, spec: LinkSpec, clock: _Clock, schedule: Schedule, seed: int) -> None:
        self.spec = spec
        self.clock = clock
        self.timelines = {d: schedule.timeline(spec.name, d) for d in DIRECTIONS}
        self.impairers = {d: Impairer(self.timelines[d], seed, spec.name, d) for d in DIRECTIONS}
        self.counters = {d: Counters() for d in DIRECTIONS}
        self.bound: tuple[Any, ...] = spec.listen

    def stats(self) -> dict[str, Any]:
        return {"kind": self.spec.kind, **{d: dataclasses.asdict(self.counters[d]) for d in DIRECTIONS}}


_DRAIN = 64  # datagrams read per wake-up at most, so that due sends and the other links get their turn


async def _udp_socket(loop: asyncio.AbstractEventLoop, host: str, port: int, *,
                      connect: bool) -> socket.socket:
    """A non-blocking UDP socket bound to (host, port), or connected to it."""
    family = _family(host)
    addr = (await loop.getaddrinfo(host, port, family=family, type=socket.SOCK_DGRAM))[0][4]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setblocking(False)
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            sock.setsockopt(socket.SOL_SOCKET, opt, _SOCKET_BUFFER_BYTES)
        if connect:
            sock.connect(addr)
        else:
            sock.bind(addr)
    except OSError:
        sock.close()
        raise
    return sock


class _UdpSocket:
    """One UDP socket of a link, read on the event loop until it would block (at most ``_DRAIN``).

    Plain sockets rather than asyncio's datagram transports: one wake-up reads every waiting
    datagram, and a send that finds the socket buffer full drops the datagram (counted
    ``errors``), as the kernel would, instead of queueing it without bound.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, sock: socket.socket,
                 on_datagram: Callable[[bytes, Any], None], sends: Counters) -> None:
        self.loop, self.sock, self.on_datagram, self.sends = loop, sock, on_datagram, sends
        self.open = True
        loop.add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        for _ in range(_DRAIN):
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable after an earlier send: the peer is not there (yet)
                self.sends.errors += 1
                continue
            self.on_datagram(data, addr)

    def send(self, payload: bytes, addr: Any, c: Counters) -> None:
        if not self.open:
            return
        try:
            if addr is None:
                self.sock.send(payload)
            else:
                self.sock.sendto(payload, addr)
        except OSError:
            c.errors += 1
            return
        c.sent(len(payload))

    def close(self) -> None:
        if self.open:
            self.open = False
            self.loop.remove_reader(self.sock.fileno())
            self.sock.close()


class _UdpLink(_Link):
    """A UDP link: A is bound where the client sends, B's socket is connected to the target."""

    client: Any = None
    _a: _UdpSocket
    _b: _UdpSocket

    async def start(self) -> None:
        loop = self.clock.loop
        (lh, lp), (th, tp) = self.spec.listen, self.spec.target
        b = await _udp_socket(loop, th, tp, connect=True)
        try:
            a = await _udp_socket(loop, lh, lp, connect=False)
        except OSError:
            b.close()
            raise
        # B first: a datagram from A is forwarded to B at once.
        self._b = _UdpSocket(loop, b, self._from_b, self.counters["a_to_b"])
        self._a = _UdpSocket(loop, a, self._from_a, self.counters["b_to_a"])
        self.bound = a.getsockname()

    def _from_a(self, data: bytes, addr: Any) -> None:
        self.client = addr
        self._relay("a_to_b", data, self._b, None)

    def _from_b(self, data: bytes, _addr: Any) -> None:
        if self.client is None:
            # Only the target reaches this socket (it is connected), and it learns the socket's
            # address from the client's datagrams; one that guessed it earlier is dropped.
            c = self.counters["b_to_a"]
            c.packets_in += 1
            c.bytes_in += len(data)
            c.dropped += 1
            return
        self._relay("b_to_a", data, self._a, self.client)

    def _relay(self, d: Direction, data: bytes, out: _UdpSocket, addr: Any) -> None:
        v = self.impairers[d].datagram(self.clock.now(), data)
        c = self.counters[d]
        c.arrived(len(data), v)
        for at, payload in v.sends:
            self.clock.call_at(at, out.send, payload, addr, c)

    def close(self) -> None:
        self._a.close()
        self._b.close()


class _End(asyncio.Protocol):
    """One socket of a relayed TCP connection: A (accepted) or B (to the target)."""

    transport: asyncio.Transport | None = None

    def __init__(self, conn: _Connection) -> None:
        self.conn = conn

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.conn.made(self)

    def data_received(self, data: bytes) -> None:
        self.conn.source_of(self).push(data)

    def eof_received(self) -> bool:
        self.conn.source_of(self).end()
        return True  # keep the socket open for the other direction (half-close)

    def connection_lost(self, exc: Exception | None) -> None:
        self.conn.lost(self)

    def pause_writing(self) -> None:
        self.conn.sink_of(self).set_sink_full(True)

    def resume_writing(self) -> None:
        self.conn.sink_of(self).set_sink_full(False)


class _Pipe:
    """One direction of one TCP connection: impaired chunks, written in order at their send times."""

    def __init__(self, conn: _Connection, d: Direction, source: _End, sink: _End) -> None:
        self.conn, self.d, self.source, self.sink = conn, d, source, sink
        self.counters = conn.link.counters[d]
        self.queue: deque[tuple[float, bytes]] = deque()
        self.queued_bytes = 0
        self.last_at = 0.0
        self.timer: asyncio.TimerHandle | None = None
        self.eof = False
        self.finished = False  # EOF passed on, or the sink is gone
        self.sink_full = False

    def push(self, data: bytes) -> None:
        if self.finished:  # the sink is gone: nowhere to send it
            self.counters.packets_in += 1
            self.counters.bytes_in += len(data)
            self.counters.dropped += 1
            return
        link = self.conn.link
        t = link.clock.now()
        v = link.impairers[self.d].chunk(t, data)
        self.counters.arrived(len(data), v)
        at, payload = v.sends[0]
        if self.last_at > at:  # a chunk never overtakes the one before it: it waits behind it
            at = self.last_at
            self.counters.delayed += not v.delayed and at > t
        self.last_at = at
        self.queue.append((at, payload))
        self.queued_bytes += len(payload)
        self.flush()

    def end(self) -> None:
        self.eof = True
        self.flush()

    def flush(self) -> None:
        """Write every chunk that is due, arm the timer for the next one, pass EOF on when drained."""
        if self.finished:
            return
        out = self.sink.transport
        if out is not None:  # else B is still connecting: its connection_made flushes
            clock = self.conn.link.clock
            now = clock.now()
            while self.queue and self.queue[0][0] <= now:
                _, payload = self.queue.popleft()
                self.queued_bytes -= len(payload)
                out.write(payload)
                self.counters.sent(len(payload))
            if self.queue:
                head = self.queue[0][0]
                # A pending timer is for this head or an earlier one (send times never decrease):
                # when it fires, flush() arms the next.
                if self.timer is None and math.isfinite(head):
                    self.timer = clock.loop.call_at(clock.t0 + head, self._due)
            elif self.eof:
                self.finished = True
                if out.can_write_eof():
                    out.write_eof()
                self.conn.check_finished()
                return
        self._throttle()

    def _due(self) -> None:
        self.timer = None
        self.flush()

    def set_sink_full(self, full: bool) -> None:
        self.sink_full = full
        self._throttle()

    def _throttle(self) -> None:
        src = self.source.transport
        if src is None or src.is_closing():
            return
        if self.sink_full or self.queued_bytes > QUEUE_HIGH_BYTES:
            src.pause_reading()
        elif self.queued_bytes < QUEUE_HIGH_BYTES // 4:
            src.resume_reading()

    def discard(self) -> None:
        """Drop what is queued (counted ``dropped``) and stop."""
        self.counters.dropped += len(self.queue)
        self.queue.clear()
        self.queued_bytes = 0
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        self.finished = True


class _Connection:
    """One accepted connection and its connection to the target, with a pipe each way."""

    def __init__(self, link: _TcpLink) -> None:
        self.link = link
        self.a, self.b = _End(self), _End(self)
        self.pipes = {"a_to_b": _Pipe(self, "a_to_b", self.a, self.b),
                      "b_to_a": _Pipe(self, "b_to_a", self.b, self.a)}
        self.connecting: asyncio.Task[Any] | None = None
        self.closed = False

    def source_of(self, end: _End) -> _Pipe:
        return self.pipes["a_to_b" if end is self.a else "b_to_a"]

    def sink_of(self, end: _End) -> _Pipe:
        return self.pipes["b_to_a" if end is self.a else "a_to_b"]

    def made(self, end: _End) -> None:
        if self.closed:
            self.abort()
        elif end is self.a:
            self.link.accepted(self)
        else:
            self.sink_of(end).flush()  # chunks read from A while B was connecting

    def connect(self) -> None:
        self.connecting = self.link.clock.loop.create_task(self._connect())

    async def _connect(self) -> None:
        host, port = self.link.spec.target
        try:
            await self.link.clock.loop.create_connection(lambda: self.b, host, port, family=_family(host))
        except OSError as exc:
            self.link.counters["a_to_b"].errors += 1
            spec = self.link.spec
            log.warning("%s: cannot connect to %s: %s", spec.name, _show(spec.target), exc)
            self.abort()

    def lost(self, end: _End) -> None:
        # The sink side is gone: what was queued for it cannot be delivered. The source side is
        # gone: what it sent so far still goes out, then EOF.
        self.sink_of(end).discard()
        self.source_of(end).end()
        self.check_finished()

    def check_finished(self) -> None:
        if all(p.finished for p in self.pipes.values()):
            self.close(abort=False)

    def abort(self) -> None:
        for p in self.pipes.values():
            p.discard()
        self.close(abort=True)

    def close(self, *, abort: bool) -> None:
        self.closed = True
        self.link.connections.discard(self)
        if self.connecting is not None:
            self.connecting.cancel()
        for end in (self.a, self.b):
            if end.transport is not None:
                if abort:
                    end.transport.abort()
                else:
                    end.transport.close()


class _TcpLink(_Link):
    """A TCP link: accepts on A, one connection to B per accepted connection."""

    _server: asyncio.Server

    def __init__(self, spec: LinkSpec, clock: _Clock, schedule: Schedule, seed: int,
                 outage: Literal["stall", "close"]) -> None:
        super().__init__(spec, clock, schedule, seed)
        self.outage = outage
        self.connections: set[_Connection] = set()
        self.n_accepted = 0

    async def start(self) -> None:
        host, port = self.spec.listen
        self._server = await self.clock.loop.create_server(lambda: _Connection(self).a, host, port,
                                                           family=_family(host), reuse_address=True)
        self.bound = self._server.sockets[0].getsockname()
        if self.outage == "close":
            for t in sorted({t for tl in self.timelines.values() for t in tl.down_starts()}):
                self.clock.call_at(t, self._outage_begins)

    def _down(self) -> bool:
        t = self.clock.now()
        return any(tl.at(t).down for tl in self.timelines.values())

    def accepted(self, conn: _Connection) -> None:
        self.n_accepted += 1
        if self.outage == "close" and self._down():
            conn.abort()
            return
        self.connections.add(conn)
        conn.connect()

    def _outage_begins(self) -> None:
        for conn in list(self.connections):
            conn.abort()

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "connections": self.n_accepted, "open": len(self.connections)}

    def close(self) -> None:
        self._server.close()
        for conn in list(self.connections):
            conn.abort()


def _emit(out: TextIO, event: dict[str, Any]) -> None:
    out.write(json.dumps(event, separators=(",", ":")) + "\n")
    out.flush()


async def serve(links: Sequence[LinkSpec], schedule: Schedule, *, seed: int = 0,
                tcp_outage: Literal["stall", "close"] = "stall", stats_every: float | None = None,
                out: TextIO) -> None:
    """Run the relay until SIGINT or SIGTERM.

    Parameters
    ----------
    links : sequence of LinkSpec
        The links, with unique names.
    schedule : Schedule
        The impairment of every link and direction over time.
    seed : int
        The run's seed (>= 0): each link direction draws from its own stream of it.
    tcp_outage : {"stall", "close"}
        What a TCP link's outage does (see the module docstring).
    stats_every : float, optional
        Period of the ``stats`` lines, s; None: only the final one.
    out : TextIO
        Where the JSON lines go.

    Raises
    ------
    RelayError
        When a socket cannot be bound or a host does not resolve.
    """
    loop = asyncio.get_running_loop()
    clock = _Clock(loop)
    relays: list[_UdpLink | _TcpLink] = [
        _UdpLink(s, clock, schedule, seed) if s.kind == "udp"
        else _TcpLink(s, clock, schedule, seed, tcp_outage)
        for s in links
    ]
    started: list[_UdpLink | _TcpLink] = []
    try:
        for r in relays:
            try:
                await r.start()
            except OSError as exc:
                raise RelayError(f"{r.spec.name}: cannot open {r.spec.kind} {_show(r.spec.listen)} -> "
                                 f"{_show(r.spec.target)}: {exc.strerror or exc}") from None
            started.append(r)
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        _emit(out, {"event": "ready", "t0_monotonic": clock.t0, "links": {
            r.spec.name: {"kind": r.spec.kind, "listen": _show(r.bound), "target": _show(r.spec.target)}
            for r in relays}})

        def stats(final: bool = False) -> dict[str, Any]:
            return {"event": "stats", "final": final, "t_s": round(clock.now(), 6),
                    "links": {r.spec.name: r.stats() for r in relays}}

        if stats_every is None:
            await stop.wait()
        else:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(stop.wait(), stats_every)
                except TimeoutError:
                    _emit(out, stats())
        _emit(out, stats(final=True))
    finally:
        for r in started:
            r.close()
