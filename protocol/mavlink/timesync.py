"""The clock part of the wire contract: TIMESYNC round trips and SYSTEM_TIME, as PX4 speaks them.

- TIMESYNC: a request carries ``tc1 = 0`` and ``ts1`` = the sender's clock (ns); the answer
  carries ``tc1`` = the answering side's clock (ns; PX4: its time since boot) and the request's
  ``ts1``, so the requester can match it and time the round trip. A message with ``tc1 != 0`` is
  an answer and is never answered. Dialects that give TIMESYNC ``target_system`` and
  ``target_component`` address the answer to the request's sender (``timesync_reply``).
- SYSTEM_TIME: ``time_unix_usec`` (µs since the Unix epoch; 0: the vehicle has no Unix time)
  and ``time_boot_ms`` (ms since boot) of one instant.

Nothing here reads a clock: every time is passed in.
"""

from __future__ import annotations

from typing import Any

from protocol.mavlink.endpoint import mavlink

__all__ = [
    "TIMESYNC_HAS_TARGET",
    "is_timesync_request",
    "system_time_msg",
    "timesync_reply",
    "timesync_request",
]

TIMESYNC_HAS_TARGET = "target_system" in mavlink.MAVLink_timesync_message.fieldnames
"""Whether this dialect's TIMESYNC has ``target_system``/``target_component`` (newer common.xml)."""

_UINT32 = 0xFFFFFFFF


def timesync_request(ts1_ns: int, target_system: int = 0, target_component: int = 0) -> Any:
    """A TIMESYNC request (``tc1 = 0``) stamped ``ts1_ns``, the requester's clock in ns.

    ``target_system``/``target_component`` are used only where the dialect has them (0: broadcast).
    """
    if TIMESYNC_HAS_TARGET:
        return mavlink.MAVLink_timesync_message(0, int(ts1_ns), target_system, target_component)
    return mavlink.MAVLink_timesync_message(0, int(ts1_ns))


def is_timesync_request(msg: Any) -> bool:
    """True for a TIMESYNC request (``tc1 == 0``), False for an answer."""
    return int(msg.tc1) == 0


def timesync_reply(request: Any, tc1_ns: int) -> Any:
    """PX4's answer to a TIMESYNC ``request``: ``tc1 = tc1_ns`` (the answering clock, ns), ``ts1`` echoed.

    ``tc1_ns`` must be positive: 0 would make the answer a request.
    """
    if tc1_ns <= 0:
        raise ValueError(f"tc1 = {tc1_ns} ns: an answer needs a positive tc1 (0 marks a request)")
    if TIMESYNC_HAS_TARGET:
        return mavlink.MAVLink_timesync_message(int(tc1_ns), int(request.ts1), request.get_srcSystem(),
                                                request.get_srcComponent())
    return mavlink.MAVLink_timesync_message(int(tc1_ns), int(request.ts1))


def system_time_msg(boot_ms: int, unix_minus_boot_us: int | None) -> Any:
    """SYSTEM_TIME of the instant ``boot_ms`` (ms since boot), its Unix time boot + the given offset.

    The Unix time is computed from the same whole milliseconds as ``time_boot_ms``, so that both
    fields name one instant exactly. ``unix_minus_boot_us`` None (no Unix time) sends 0, as PX4
    without a time source; ``time_boot_ms`` wraps at 2**32 ms as on the wire.
    """
    unix_us = 0 if unix_minus_boot_us is None else max(0, boot_ms * 1000 + unix_minus_boot_us)
    return mavlink.MAVLink_system_time_message(unix_us, boot_ms & _UINT32)
