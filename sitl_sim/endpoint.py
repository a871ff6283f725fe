"""One UDP MAVLink link of a simulated vehicle, as PX4 SITL runs it.

The link binds a local UDP port and sends to a configured ``host:port`` (PX4:
14540+i for the offboard API, 14550 for the ground station) until it is
*pinned* to the one address its ground station speaks from. The pinning rule:

- The link pins to the source of the first valid message from a ground station
  (signed, when signing is on): a HEARTBEAT of a ground station or a companion
  computer (``MAV_TYPE_GCS``, ``MAV_TYPE_ONBOARD_CONTROLLER``), or any message
  addressed to this vehicle (``target_system`` its sysid or 0 and
  ``target_component`` its compid or 0, as the autopilot takes them), from any
  system but the vehicle's own. The second kind is what pins ``gcs serve``,
  which sends no HEARTBEAT; MAVSDK, MAVProxy and QGroundControl pin by their
  first heartbeat. Telemetry from other vehicles (and this vehicle's own frames
  reflected back) addresses no vehicle, so it never pins.
- Pinned, the link sends only to its peer, and receives the peer's datagrams on
  a socket of their own (the *lane*: the same port, connected to the peer), so
  a stranger's flood can neither crowd them out of the socket's buffer nor queue
  ahead of them; ``receive`` reads the lane first. It re-pins on a signed ground-station
  HEARTBEAT from another address (signing on), or on any pinning message once
  the peer has sent nothing valid for ``peer_loss_s`` (the link was lost, as
  PX4's COM_DL_LOSS_T). Every other datagram from another address is counted in
  ``LinkStats.strangers`` and dropped whole, never answered; it is still parsed,
  since only its content can tell whether it may re-pin the link.
- Before the first pin, valid messages from anyone reach the autopilot as
  before, and the replies go to the configured address.

Receiving is robust: every datagram is parsed on its own (a truncated frame
never swallows the start of the next datagram), and garbage, truncated frames,
bad CRCs, unknown message ids and signature failures are counted in
``LinkStats`` and dropped, never raised. With a signing key, outgoing messages
are signed and incoming ones enforced by ``protocol.mavlink.setup_signing``
(HEARTBEAT and RADIO_STATUS may come unsigned, as PX4; a forged future
timestamp cannot lock the genuine sender out).

Non-blocking, no threads: the node polls ``fileno()`` with a selector and
bounds how many datagrams each ``receive`` reads. What it leaves in the socket
is dropped by the kernel once the receive buffer is full; on Linux those drops
are read from the socket (``SO_MEMINFO``) into ``LinkStats.kernel_drops``.
"""

from __future__ import annotations

import logging
import selectors
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import Any

from protocol.mavlink import SigningKey, SigningStats, kernel_drops, mavlink, parse_datagram, setup_signing

__all__ = ["DEFAULT_RCVBUF_BYTES", "PEER_LOSS_S", "LinkStats", "MavEndpoint", "resolve_host"]

log = logging.getLogger(__name__)

DEFAULT_RCVBUF_BYTES = 512 << 10
"""Requested SO_RCVBUF of each socket (Linux doubles it).

Deep enough for a long stall's worth of genuine traffic, which the system default is not on a
busy GCS link, and no deeper: the node reads a link no faster than its budget per tick
(``NodeConfig.link_budget``), so a flood queued in the buffer delays what arrives behind it
by the buffer's depth over that rate, and a deeper buffer would only delay it longer.
"""

PEER_LOSS_S = 3.5
"""A pinned peer silent this long (s) has lost the link and may be replaced (PX4's COM_DL_LOSS_T)."""

_PINNING_HEARTBEATS = (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
_LOGGED_COUNTS = frozenset(10**k for k in range(8))


def resolve_host(host: str) -> str:
    """IPv4 address of ``host``; ``ValueError`` with the name when it does not resolve."""
    try:
        return socket.gethostbyname(host)
    except (OSError, UnicodeError) as exc:
        raise ValueError(f"host {host!r} does not resolve: {exc}") from None


@dataclass
class LinkStats:
    """Receive and send counters of one link (all drops are counted here, none raise).

    Attributes
    ----------
    datagrams, bytes : int
        Read from the link's sockets.
    messages : int
        Valid frames among them, a stranger's included.
    garbage, truncated, bad_crc, malformed, unknown_id, rejected_signature : int
        Why a datagram or frame was refused (``protocol.mavlink.FrameStats``).
    strangers : int
        Datagrams from another address than the pinned peer, dropped whole (what they held
        is counted in the fields above as well).
    kernel_drops : int
        Datagrams the kernel dropped unread because a socket's receive buffer was full (Linux;
        read when the endpoint closes).
    sent, send_errors, pack_errors : int
        Frames sent; sends that failed; messages that did not pack.
    peer_changes : int
        Pins to an address other than the one the link was sending to.
    signing : SigningStats or None
        The signing counters, with a key.
    """

    datagrams: int = 0
    bytes: int = 0
    messages: int = 0
    garbage: int = 0
    truncated: int = 0
    bad_crc: int = 0
    malformed: int = 0
    unknown_id: int = 0
    rejected_signature: int = 0
    strangers: int = 0
    kernel_drops: int = 0
    sent: int = 0
    send_errors: int = 0
    pack_errors: int = 0
    peer_changes: int = 0
    signing: SigningStats | None = field(default=None, repr=False)

    @property
    def dropped(self) -> int:
        """Everything received that did not become a message."""
        return (self.garbage + self.truncated + self.bad_crc + self.malformed + self.unknown_id
                + self.rejected_signature)


class MavEndpoint:
    """A UDP MAVLink 2 endpoint for one vehicle link (see the module docstring).

    ``local`` is the (host, port) to bind (port 0: any free port); ``remote``
    the destination until the link pins its peer. ``sysid``/``compid`` are the
    vehicle's, stamped on everything sent. ``peer_loss_s``: silence of the pinned
    peer after which another sender may pin the link. ``peer`` is where the link
    sends; ``pinned`` says whether a ground station has been pinned there.
    ``link_id`` is the vehicle's number of the link (its signing link id too).
    """

    def __init__(
        self,
        name: str,
        local: tuple[str, int],
        remote: tuple[str, int],
        sysid: int,
        compid: int = 1,
        *,
        key: SigningKey | None = None,
        link_id: int = 0,
        rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES,
        peer_loss_s: float = PEER_LOSS_S,
    ) -> None:
        self.name = name
        self.link_id = link_id
        self.stats = LinkStats()
        self.peer: tuple[str, int] = (resolve_host(remote[0]), int(remote[1]))
        self.pinned = False
        self.peer_loss_s = peer_loss_s
        self._sysid = sysid
        self._compid = compid
        self._peer_heard_s = -float("inf")
        self._rcvbuf_bytes = rcvbuf_bytes
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._lane: socket.socket | None = None
        self._lane_drops = 0
        self._poller = selectors.DefaultSelector()
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            self._sock.setblocking(False)
            self._sock.bind((resolve_host(local[0]) if local[0] else "", int(local[1])))
            self._poller.register(self._sock, selectors.EVENT_READ)
        except OSError:
            self._sock.close()
            self._poller.close()
            raise
        self.mav: Any = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self._signed = key is not None
        if key is not None:
            self.stats.signing = setup_signing(self, key, link_id=link_id)

    # pymavlink's signing setup expects a mavutil-like connection: these two members are that.

    def setup_signing(self, secret_key: bytes, sign_outgoing: bool = True,
                      allow_unsigned_callback: Any = None, initial_timestamp: int | None = None,
                      link_id: int | None = None) -> None:
        """Set this endpoint's MAVLink 2 signing state, as mavutil's ``setup_signing`` does.

        ``initial_timestamp`` is in 10 µs units since 2015-01-01 UTC (0 when not given);
        ``link_id`` defaults to 0.
        """
        s = self.mav.signing
        s.secret_key = secret_key
        s.sign_outgoing = sign_outgoing
        s.allow_unsigned_callback = allow_unsigned_callback
        s.link_id = 0 if link_id is None else link_id
        s.timestamp = 0 if initial_timestamp is None else initial_timestamp

    def write(self, buf: bytes) -> None:
        """Pymavlink's send path: one packed frame to the current peer (errors counted, not raised)."""
        try:
            self._sock.sendto(buf, self.peer)
            self.stats.sent += 1
        except OSError as exc:
            self.stats.send_errors += 1
            if self.stats.send_errors in (1, 10, 100, 1000):
                log.warning("%s: send to %s failed (%s errors so far): %s", self.name, self.peer,
                            self.stats.send_errors, exc)

    # ------------------------------------------------------------------ public

    @property
    def local_address(self) -> tuple[str, int]:
        """The (host, port) this endpoint's UDP socket is bound to."""
        host, port = self._sock.getsockname()[:2]
        return host, port

    def fileno(self) -> int:
        """A descriptor readable when a datagram waits (the link's own selector), for ``selectors``."""
        return self._poller.fileno()

    def send(self, msg: Any) -> None:
        """Pack (sequence number, signature) and send one message to the peer.

        A message whose fields do not pack (a bug upstream) is counted in
        ``pack_errors`` and logged, not raised: one bad reply must not stop the link.
        """
        try:
            self.mav.send(msg)
        except (struct.error, ValueError, TypeError, OverflowError) as exc:
            self.stats.pack_errors += 1
            log.error("%s: cannot pack %s: %s", self.name, msg.get_type(), exc)

    def send_all(self, msgs: list[Any]) -> None:
        """Send each message of ``msgs`` in order, as ``send`` does."""
        for m in msgs:
            self.send(m)

    def receive(self, max_datagrams: int = 1000) -> list[Any]:
        """Read up to ``max_datagrams`` waiting datagrams.

        Parameters
        ----------
        max_datagrams
            The most datagrams this call takes, the pinned peer's lane first; the rest wait in
            the sockets.

        Returns
        -------
        list
            The valid messages of the pinned peer (before the first pin: of anyone), in order;
            a stranger's are counted and dropped (see the module docstring).
        """
        out: list[Any] = []
        now = time.monotonic()
        left = max_datagrams
        if self._lane is not None:
            left -= self._read(self._lane, left, out, now)
        self._read(self._sock, left, out, now)
        return out

    def close(self) -> None:
        """Read the kernel's drop count into ``stats.kernel_drops``, then close the sockets."""
        self._close_lane()
        drops = kernel_drops(self._sock)
        if drops is not None:
            self.stats.kernel_drops = drops + self._lane_drops
        self._poller.close()
        self._sock.close()

    def _read(self, sock: socket.socket, n: int, out: list[Any], now: float) -> int:
        """Read up to ``n`` datagrams from ``sock`` into ``out`` (what ``_admit`` lets in); how many."""
        for k in range(n):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return k
            except OSError as exc:
                # An ICMP error for what the link sent (on the lane: the peer's port closed; on the
                # main socket on some systems); the link stays up.
                self.stats.send_errors += 1
                log.debug("%s: recvfrom: %s", self.name, exc)
                continue
            self.stats.datagrams += 1
            self.stats.bytes += len(data)
            msgs = self._parse(data)
            if self._admit(msgs, (addr[0], addr[1]), now):
                out.extend(msgs)
        return n

    # ------------------------------------------------------------------ pinning

    def _admit(self, msgs: list[Any], addr: tuple[str, int], now: float) -> bool:
        """Whether the messages of one datagram from ``addr`` reach the vehicle; pins on the way."""
        if self.pinned and addr == self.peer:
            if msgs:
                self._peer_heard_s = now
            return True
        lost = not self.pinned or now - self._peer_heard_s > self.peer_loss_s
        if msgs and self._pins(msgs, lost):
            if addr != self.peer:
                self.stats.peer_changes += 1
            why = ("" if not self.pinned else f" (the peer was silent over {self.peer_loss_s:g} s)" if lost
                   else " (signed ground-station heartbeat)")
            log.info("%s: pinned to %s:%d%s", self.name, addr[0], addr[1], why)
            self.peer = addr
            self.pinned = True
            self._peer_heard_s = now
            self._open_lane(addr)
            return True
        if not self.pinned:
            return True
        self.stats.strangers += 1
        if self.stats.strangers in _LOGGED_COUNTS:
            log.warning("%s: datagram from %s:%d dropped, the link is pinned to %s:%d (%d strangers so "
                        "far)", self.name, addr[0], addr[1], self.peer[0], self.peer[1], self.stats.strangers)
        return False

    def _pins(self, msgs: list[Any], lost: bool) -> bool:
        """Whether one of ``msgs`` pins the link: any pinning message if ``lost``, else a signed heartbeat."""
        for m in msgs:
            if self._signed and not m.get_signed():
                continue
            if m.get_srcSystem() == self._sysid:
                continue  # this vehicle's own frames, reflected back
            if m.get_type() == "HEARTBEAT":
                if m.type in _PINNING_HEARTBEATS and (lost or self._signed):
                    return True
            elif lost and getattr(m, "target_system", None) in (0, self._sysid) and \
                    getattr(m, "target_component", 0) in (0, self._compid):
                return True
        return False

    def _open_lane(self, peer: tuple[str, int]) -> None:
        """Give the pinned peer a socket of its own: bound to this link's port, connected to the peer.

        The kernel hands a datagram to the bound socket that matches it best, so the peer's
        datagrams go to the lane and a stranger's flood, filling the main socket's buffer, can
        neither crowd them out nor queue ahead of them. Only received on: replies still go out of
        the main socket. Being connected, the lane is where the kernel reports the ICMP errors
        of a peer whose port has closed (counted in ``send_errors``). Without a lane (the port
        cannot be shared), the peer's datagrams come on the main socket.
        """
        self._close_lane()
        lane = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        reuse = (socket.SOL_SOCKET, socket.SO_REUSEADDR)
        try:
            # The port is shared only while the lane binds: set before that, a socket asking for any
            # free port could be given one in use, and a third socket could bind this one.
            self._sock.setsockopt(*reuse, 1)
            lane.setsockopt(*reuse, 1)
            lane.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self._rcvbuf_bytes)
            lane.setblocking(False)
            lane.bind(self._sock.getsockname())
            lane.connect(peer)
            lane.setsockopt(*reuse, 0)
            self._poller.register(lane, selectors.EVENT_READ)
        except OSError as exc:
            lane.close()
            log.warning("%s: no socket of its own for the peer %s:%d (%s); it shares the link's", self.name,
                        peer[0], peer[1], exc)
            return
        finally:
            self._sock.setsockopt(*reuse, 0)
        self._lane = lane

    def _close_lane(self) -> None:
        lane, self._lane = self._lane, None
        if lane is None:
            return
        self._lane_drops += kernel_drops(lane) or 0
        self._poller.unregister(lane)
        lane.close()

    # ------------------------------------------------------------------ parsing

    def _parse(self, data: bytes) -> list[Any]:
        """The valid messages of one datagram; the rest counted in ``stats`` by reason, never raised.

        The framer is the ground station's too (``protocol.mavlink.parse_datagram``).
        """
        return parse_datagram(self.mav, data, self.stats)
