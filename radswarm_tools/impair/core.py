"""The pure core of the relay: what one datagram or stream chunk becomes, and when it is sent.

No sockets, no clocks: time is an argument (seconds since the relay started) and randomness
comes from a seeded ``numpy.random.Generator`` per link and direction, so a run is a pure
function of the packets' arrival times, the schedule and the seed.

Each packet (UDP datagram or TCP chunk) takes one row of six uniform draws in [0, 1), used in
a fixed order: loss, duplication, reordering, corruption, jitter, the corrupted bit. Every
row is drawn whether or not the impairment uses it, so the k-th packet's fate depends on the
seed, the link, the direction, k and the impairment in force, never on the other settings: a
loss pattern stays the same when, say, corruption is switched on.

Datagrams (``plan_datagram``), as netem treats them:

- *down* or lost (probability ``loss``): dropped;
- delayed by ``delay_s`` plus a uniform jitter in [-``jitter_s``, +``jitter_s``], clipped at
  zero (so datagrams closer together than the jitter can swap, as on a real radio link);
- reordered (probability ``reorder``): held back a further ``reorder_s``, so that the
  datagrams arriving within that time overtake it;
- corrupted (probability ``corrupt``): one bit flipped, the length kept;
- duplicated (probability ``duplicate``): sent twice, the copy identical and at the same time.

Stream chunks (``plan_chunk``), where the kernels at both ends keep TCP reliable and ordered:

- a lost chunk is retransmitted: it costs one retransmission timeout (``TCP_RTO_S``) more,
  never its bytes;
- delay and jitter as for datagrams (the relay keeps the chunks of a direction in order, so a
  later chunk waits behind a delayed one: head-of-line blocking, as in TCP);
- corruption flips one bit of the chunk (TCP's checksum would catch most such errors on a
  real link; here they reach the application, to exercise its own checks);
- duplication and reordering do not apply (TCP's receiver would discard or reorder them);
- *down* stalls the chunk until the link is up again (the relay's ``close`` outage mode, which
  closes connections instead, is decided in the I/O layer).
"""

from __future__ import annotations

import bisect
import math
import zlib
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

__all__ = [
    "DIRECTIONS",
    "IMPAIRMENT_KEYS",
    "LIMITS",
    "TCP_RTO_S",
    "Direction",
    "Impairer",
    "Impairment",
    "Timeline",
    "Verdict",
    "check_range",
    "flip_bit",
    "plan_chunk",
    "plan_datagram",
    "stream_seed",
]

Direction = Literal["a_to_b", "b_to_a"]
DIRECTIONS: tuple[Direction, Direction] = ("a_to_b", "b_to_a")
"""``a_to_b``: from the relay's listening side (A) to its target (B); ``b_to_a``: the replies."""

TCP_RTO_S = 0.2
"""What a lost TCP chunk costs, s: one retransmission timeout at Linux's minimum (``TCP_RTO_MIN``)."""

LIMITS: dict[str, tuple[float, float]] = {
    "loss": (0.0, 1.0),
    "delay_s": (0.0, 60.0),
    "jitter_s": (0.0, 60.0),
    "duplicate": (0.0, 1.0),
    "reorder": (0.0, 1.0),
    "reorder_s": (0.0, 60.0),
    "corrupt": (0.0, 1.0),
}
"""Closed range of every numeric impairment key, for the dataclass, the scenario file and the CLI."""

_DRAWS_PER_PACKET = 6
_BLOCK_ROWS = 1024  # draws are taken from numpy in blocks: one call per packet would cost ~1 µs each


def check_range(key: str, value: float) -> float:
    """``value`` if it lies in ``LIMITS[key]``, else ``ValueError`` naming the key.

    Parameters
    ----------
    key : str
        A numeric field of ``Impairment``.
    value : float
        The value to check (NaN and infinities are out of every range).

    Returns
    -------
    float
        ``value``, as a float.
    """
    lo, hi = LIMITS[key]
    if not (lo <= value <= hi):  # written this way round so that NaN fails too
        raise ValueError(f"{key} = {value!r}: must be in [{lo:g}, {hi:g}]")
    return float(value)


@dataclass(frozen=True, slots=True)
class Impairment:
    """What one direction of one link does to its traffic at some instant.

    Attributes
    ----------
    loss : float
        Probability that a datagram is dropped (a TCP chunk: retransmitted), in [0, 1].
    delay_s : float
        Added one-way delay, s, in [0, 60].
    jitter_s : float
        Half-width of the uniform jitter added to the delay, s, in [0, 60]; the delay is clipped
        at zero.
    duplicate : float
        Probability that a datagram is sent twice, in [0, 1] (not applied to TCP).
    reorder : float
        Probability that a datagram is held back by ``reorder_s``, in [0, 1] (not applied to TCP).
    reorder_s : float
        How long a reordered datagram is held back beyond its delay, s, in [0, 60].
    corrupt : float
        Probability that one bit of a datagram or chunk is flipped, in [0, 1].
    down : bool
        The link is out: datagrams are dropped, TCP chunks stall (or connections close, in the
        relay's ``close`` outage mode).
    """

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.02
    corrupt: float = 0.0
    down: bool = False

    def __post_init__(self) -> None:
        for key in LIMITS:
            check_range(key, getattr(self, key))


IMPAIRMENT_KEYS: tuple[str, ...] = tuple(f.name for f in fields(Impairment))


@dataclass(frozen=True, slots=True)
class Verdict:
    """What became of one packet: the copies to send and what was done to it.

    Attributes
    ----------
    sends : tuple of (float, bytes)
        ``(send time, payload)`` of each copy to send, send time in s since the relay started
        (``math.inf``: held until further notice); empty when the packet was dropped.
    dropped : bool
        Lost or dropped by an outage (datagrams only).
    duplicated : bool
        Sent twice.
    corrupted : bool
        One bit flipped.
    reordered : bool
        Held back by ``reorder_s`` for later packets to overtake it.
    retransmitted : bool
        A TCP chunk "lost" once: delayed by ``TCP_RTO_S``.
    delayed : bool
        Sent later than it arrived.
    """

    sends: tuple[tuple[float, bytes], ...]
    dropped: bool = False
    duplicated: bool = False
    corrupted: bool = False
    reordered: bool = False
    retransmitted: bool = False
    delayed: bool = False


def flip_bit(data: bytes, bit: int) -> bytes:
    """``data`` with bit ``bit`` flipped (bit 0: the least significant bit of the first byte)."""
    out = bytearray(data)
    out[bit >> 3] ^= 1 << (bit & 7)
    return bytes(out)


def _delay(imp: Impairment, u_jitter: float) -> float:
    """Delay plus jitter, s, never negative."""
    if imp.jitter_s == 0.0:
        return imp.delay_s
    return max(0.0, imp.delay_s + imp.jitter_s * (2.0 * u_jitter - 1.0))


def _corrupted(imp: Impairment, data: bytes, u_corrupt: float, u_bit: float) -> bytes | None:
    """``data`` with one bit flipped, or None when it is left alone."""
    if not data or u_corrupt >= imp.corrupt:
        return None
    return flip_bit(data, int(u_bit * 8 * len(data)))


def plan_datagram(imp: Impairment, t: float, packet: bytes, u: list[float]) -> Verdict:
    """The fate of one datagram under ``imp``.

    Parameters
    ----------
    imp : Impairment
        The impairment in force at ``t`` for the datagram's link and direction.
    t : float
        Arrival time, s since the relay started.
    packet : bytes
        The datagram.
    u : list of float
        Six uniform draws in [0, 1): loss, duplication, reordering, corruption, jitter, bit.

    Returns
    -------
    Verdict
        The copies to send (none, one or two) and their send times, s.
    """
    if imp.down or u[0] < imp.loss:
        return Verdict((), dropped=True)
    delay = _delay(imp, u[4])
    reordered = u[2] < imp.reorder
    if reordered:
        delay += imp.reorder_s
    flipped = _corrupted(imp, packet, u[3], u[5])
    data = packet if flipped is None else flipped
    at = t + delay
    duplicated = u[1] < imp.duplicate
    sends = ((at, data), (at, data)) if duplicated else ((at, data),)
    return Verdict(sends, duplicated=duplicated, corrupted=flipped is not None, reordered=reordered,
                   delayed=delay > 0.0)


@dataclass(frozen=True, slots=True)
class Timeline:
    """The impairment of one link and direction over time: piecewise constant.

    Attributes
    ----------
    starts : tuple of float
        Start of each segment, s since the relay started; ``starts[0] == 0``, increasing.
    values : tuple of Impairment
        The impairment from ``starts[i]`` until ``starts[i + 1]`` (the last one: forever).
    """

    starts: tuple[float, ...]
    values: tuple[Impairment, ...]

    def __post_init__(self) -> None:
        if not self.starts or self.starts[0] != 0.0 or len(self.starts) != len(self.values):
            raise ValueError("a timeline needs one impairment per segment, the first from t = 0")
        if any(b <= a for a, b in zip(self.starts, self.starts[1:], strict=False)):
            raise ValueError("timeline segments must start at increasing times")

    def _index(self, t: float) -> int:
        return max(0, bisect.bisect_right(self.starts, t) - 1)

    def at(self, t: float) -> Impairment:
        """The impairment in force at ``t`` (s since the relay started; before 0: the first)."""
        return self.values[self._index(t)]

    def up_at(self, t: float) -> float:
        """The first instant at or after ``t`` when the link is not down, s (``math.inf``: never)."""
        i = self._index(t)
        if not self.values[i].down:
            return t
        while i < len(self.values) and self.values[i].down:
            i += 1
        return self.starts[i] if i < len(self.starts) else math.inf

    def down_starts(self) -> tuple[float, ...]:
        """Every instant an outage begins, s (0 when the link is down from the start)."""
        return tuple(s for k, (s, v) in enumerate(zip(self.starts, self.values, strict=True))
                     if v.down and (k == 0 or not self.values[k - 1].down))


def plan_chunk(timeline: Timeline, t: float, chunk: bytes, u: list[float]) -> Verdict:
    """The fate of one TCP chunk (bytes read from one side of a connection), in stall mode.

    Parameters
    ----------
    timeline : Timeline
        The impairment of the chunk's link and direction over time.
    t : float
        Arrival time, s since the relay started.
    chunk : bytes
        The bytes read.
    u : list of float
        Six uniform draws in [0, 1), as for ``plan_datagram`` (duplication and reordering unused).

    Returns
    -------
    Verdict
        One send: the chunk (one bit flipped if corrupted) and its send time, s. During an
        outage the chunk is sent when the link is back, delayed as a chunk arriving then.
        The caller keeps the chunks of a direction in order (a chunk never overtakes).
    """
    start = timeline.up_at(t)
    if math.isinf(start):
        return Verdict(((math.inf, chunk),), delayed=True)
    imp = timeline.at(start)
    delay = _delay(imp, u[4])
    retransmitted = u[0] < imp.loss
    if retransmitted:
        delay += TCP_RTO_S
    flipped = _corrupted(imp, chunk, u[3], u[5])
    at = start + delay
    return Verdict(((at, chunk if flipped is None else flipped),), corrupted=flipped is not None,
                   retransmitted=retransmitted, delayed=at > t)


def stream_seed(seed: int, link: str, direction: Direction) -> np.random.SeedSequence:
    """The seed of one link direction's random stream: the run's seed, the link's name, the direction.

    The name enters through CRC-32 (stable across processes, unlike ``hash``), so adding a link
    to a run leaves the other links' streams unchanged.
    """
    return np.random.SeedSequence([seed, zlib.crc32(link.encode()), DIRECTIONS.index(direction)])


class Impairer:
    """One direction of one link: its timeline and its own seeded random stream.

    Parameters
    ----------
    timeline : Timeline
        The impairment over time.
    seed : int
        The run's seed (>= 0).
    link : str
        The link's name.
    direction : {"a_to_b", "b_to_a"}
        The direction.
    """

    def __init__(self, timeline: Timeline, seed: int, link: str, direction: Direction) -> None:
        self.timeline = timeline
        self._rng = np.random.default_rng(stream_seed(seed, link, direction))
        self._rows: list[list[float]] = []
        self._next = 0

    def _draws(self) -> list[float]:
        if self._next == len(self._rows):
            self._rows = self._rng.random((_BLOCK_ROWS, _DRAWS_PER_PACKET)).tolist()
            self._next = 0
        row = self._rows[self._next]
        self._next += 1
        return row

    def datagram(self, t: float, packet: bytes) -> Verdict:
        """The fate of a datagram arriving at ``t`` (s since the relay started); see ``plan_datagram``."""
        return plan_datagram(self.timeline.at(t), t, packet, self._draws())

    def chunk(self, t: float, chunk: bytes) -> Verdict:
        """The fate of a TCP chunk arriving at ``t`` (s since the relay started); see ``plan_chunk``."""
        return plan_chunk(self.timeline, t, chunk, self._draws())
