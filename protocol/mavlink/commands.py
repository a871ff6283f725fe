"""The MAVLink command protocol: COMMAND_LONG and its COMMAND_ACK.

The command part of the wire contract: sending a COMMAND_LONG with PX4's and
MAVSDK's conventions (unset parameters NaN, ``confirmation`` counting resends),
waiting for its ACK with retries and IN_PROGRESS handling (``command_long``) and
naming the outcome (``CommandOutcome``, ``MAV_RESULT_NAMES``).

Notes
-----
Command parameters go on the wire as the caller gives them: any frame
conversion (NED/FRD on the wire, ENU/FLU inside) is the caller's, with
``protocol.frames``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from protocol.mavlink.endpoint import mavlink

__all__ = [
    "MAV_RESULT_NAMES",
    "CommandOutcome",
    "command_long",
]

MAV_RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
    6: "CANCELLED",  # MAV_RESULT_CANCELLED; not in every pymavlink release
}


@dataclass(frozen=True)
class CommandOutcome:
    """Result of a COMMAND_LONG exchange; ``result`` is None when no final ACK came."""

    command: int
    result: int | None
    attempts: int
    progress: int = 0

    @property
    def ok(self) -> bool:
        """True when the final ACK was MAV_RESULT_ACCEPTED."""
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    @property
    def name(self) -> str:
        """Name of the result (``"ACCEPTED"``, ``"DENIED"``, ...); ``"TIMEOUT"`` when no final ACK came."""
        if self.result is None:
            return "TIMEOUT"
        return MAV_RESULT_NAMES.get(self.result, f"MAV_RESULT({self.result})")


def command_long(
    conn: Any,
    target_system: int,
    target_component: int,
    command: int,
    params: Sequence[float] = (),
    *,
    retries: int = 3,
    timeout_s: float = 0.5,
    in_progress_timeout_s: float = 10.0,
    recv_ack: Callable[[float], Any] | None = None,
) -> CommandOutcome:
    """Send COMMAND_LONG and wait for its COMMAND_ACK, resending on silence.

    Parameters beyond those given are NaN, as MAVSDK sends them ("unset" to
    PX4). Each resend increments ``confirmation`` (MAVLink command protocol).
    An IN_PROGRESS ACK stops the resends and extends the wait up to
    ``in_progress_timeout_s``. ``recv_ack(timeout)`` returns the next
    COMMAND_ACK or None; by default the connection is read directly, so pass
    your own when another thread owns the connection.
    """
    if len(params) > 7:
        raise ValueError(f"COMMAND_LONG has 7 parameters, got {len(params)}")
    p = [float(x) for x in params] + [math.nan] * (7 - len(params))

    def default_recv(timeout: float) -> Any:
        return conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout)

    recv = recv_ack or default_recv
    own = conn.mav.srcSystem
    attempts = 0
    progress = 0
    for confirmation in range(retries + 1):
        attempts += 1
        conn.mav.command_long_send(target_system, target_component, command, confirmation, *p)
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            ack = recv(remaining)
            if ack is None:
                break
            if ack.command != command:
                continue
            tgt = getattr(ack, "target_system", 0)
            if tgt not in (0, own):
                continue
            if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                progress = getattr(ack, "progress", 0)
                deadline = time.monotonic() + in_progress_timeout_s
                continue
            return CommandOutcome(command, ack.result, attempts, progress)
        if progress:
            break
    return CommandOutcome(command, None, attempts, progress)
