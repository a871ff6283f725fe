"""The mission protocol of one vehicle, as PX4's mission manager answers it: a pure state machine.

``MissionProtocol.handle(msg, now_s, link)`` takes one received message of the
protocol (MISSION_COUNT, MISSION_ITEM_INT, MISSION_ITEM, MISSION_REQUEST_LIST,
MISSION_REQUEST_INT, MISSION_REQUEST, MISSION_ACK, MISSION_CLEAR_ALL,
MISSION_SET_CURRENT) and returns the replies for the link it came on;
``tick(now_s)`` returns the retries and gives up on a silent partner, each
message with the link it is for. No sockets, no clocks: ``now_s`` is the
vehicle's time since boot (s) and ``link`` any token naming a link. The stored
lists (``stored``) are what the flight side (``sitl_sim.autopilot.auto_mission``)
flies and enforces; it is told of every change through ``on_change``.

Notes
-----
PX4 behaviour implemented here (``src/modules/mavlink/mavlink_mission.cpp``):

- Three lists, MAV_MISSION_TYPE_MISSION, _FENCE and _RALLY, of at most
  ``MAX_ITEMS`` items; one transfer at a time, with one partner (sysid, compid).
- Upload: MISSION_COUNT -> MISSION_REQUEST_INT for each item -> MISSION_ITEM_INT
  ... -> MISSION_ACK. A count beyond the list's size is answered NO_SPACE, a
  count of 0 clears the list (ACCEPTED). An item with the wrong sequence number
  is ignored and the expected one requested again; a refused item ends the
  transfer with its MAV_MISSION_RESULT (``protocol.mavlink.mission.check_item``).
  The vehicle repeats its request every 0.25 s while the partner is silent and
  gives up after 5 s ("Operation timeout"), keeping the list it had.
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT ->
  MISSION_ITEM_INT ... -> MISSION_ACK; a request for the item just sent is
  answered again, any other sequence ends the transfer with ERROR. The legacy
  MISSION_REQUEST is answered with a legacy MISSION_ITEM (float degrees) and the
  legacy MISSION_ITEM is accepted on upload, as PX4 switches between int and
  float mode.
- MISSION_CLEAR_ALL (one type, or MAV_MISSION_TYPE_ALL) answered ACCEPTED.
- While a transfer runs, a MISSION_COUNT or item from elsewhere is answered
  ERROR and a MISSION_REQUEST_LIST or MISSION_CLEAR_ALL is ignored, each with a
  STATUSTEXT, as PX4 (which never answers DENIED or INVALID_SEQUENCE).
- Messages count as addressed to the vehicle when ``target_system`` is its
  sysid and ``target_component`` its compid, MAV_COMP_ID_MISSIONPLANNER or 0.

Beyond PX4: a fence's polygons are checked whole at the end of the upload (each
vertex run as long as its vertex count says), a list type the vehicle does not
store is answered UNSUPPORTED, and an empty download ends at its MISSION_COUNT.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from enum import Enum
from typing import Any

from protocol.mavlink import mavlink
from protocol.mavlink.mission import (
    MAX_ITEMS,
    MISSION_RESULT_NAMES,
    MISSION_TYPES,
    MissionItem,
    check_item,
    item_from_msg,
    item_to_msg,
)

__all__ = ["MISSION_MESSAGES", "RETRY_S", "TIMEOUT_S", "MissionProtocol", "TransferState"]

M = mavlink

RETRY_S = 0.25
"""Time without an answer after which the vehicle repeats its MISSION_REQUEST(_INT), s (PX4's)."""
TIMEOUT_S = 5.0
"""Time without a message from the partner after which a transfer is abandoned, s (PX4's)."""

MISSION_MESSAGES = frozenset({
    "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_REQUEST_LIST", "MISSION_REQUEST",
    "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
})
"""The message types ``MissionProtocol.handle`` takes."""

_TYPE_NAMES = {M.MAV_MISSION_TYPE_MISSION: "mission", M.MAV_MISSION_TYPE_FENCE: "geofence",
               M.MAV_MISSION_TYPE_RALLY: "rally points"}

Notice = Callable[[str, str, int], None]
"""``notice(key, text, severity)``: a rate-limited STATUSTEXT (``key`` from a fixed set)."""


class TransferState(Enum):
    """What the mission manager is doing: nothing, sending a list, or receiving one."""

    IDLE = "idle"
    SENDLIST = "sendlist"
    GETLIST = "getlist"


class MissionProtocol:
    """The mission manager of one vehicle (see the module docstring).

    Parameters
    ----------
    sysid, compid
        The vehicle's MAVLink ids.
    notice
        Sends a rate-limited STATUSTEXT (``AutopilotBase._notice``).
    on_change
        Called with the list type after a list was stored or cleared.
    set_current
        Called with a sequence number for MISSION_SET_CURRENT; True if it was taken.
    """

    def __init__(self, sysid: int, compid: int, notice: Notice, on_change: Callable[[int], None],
                 set_current: Callable[[int], bool]) -> None:
        self.sysid = sysid
        self.compid = compid
        self._notice = notice
        self._on_change = on_change
        self._set_current = set_current
        self.stored: dict[int, tuple[MissionItem, ...]] = {t: () for t in MISSION_TYPES}
        """The stored lists, by MAV_MISSION_TYPE."""
        self.uploaded_current = -1
        """The item the last mission upload marked ``current`` (-1: none)."""
        self.current_seq = 0
        """The mission's active item (the flight side keeps it), marked ``current`` in downloads."""
        self.state = TransferState.IDLE
        self._partner: tuple[int, int] = (0, 0)
        self._link: Hashable = None
        self._type = M.MAV_MISSION_TYPE_MISSION
        self._seq = 0
        self._count = 0
        self._buf: list[MissionItem] = []
        self._current = -1
        self._int_mode = True
        self._t_recv = 0.0
        self._t_sent = 0.0

    # ------------------------------------------------------------------ entry points

    def handle(self, msg: Any, now_s: float, link: Hashable = None) -> list[Any]:
        """Process one message of ``MISSION_MESSAGES``; the replies for the link it came on."""
        if not self._for_me(msg):
            return []
        handler = _HANDLERS.get(msg.get_type())
        if handler is None:
            return []
        return handler(self, msg, now_s, link)

    def tick(self, now_s: float) -> list[tuple[Hashable, Any]]:
        """Retries and time-outs due at ``now_s``: (link, message) pairs for the partner's link."""
        if self.state == TransferState.GETLIST and now_s - self._t_sent > RETRY_S:
            return [(self._link, self._request(now_s))]
        if self.state != TransferState.IDLE and now_s - self._t_recv > TIMEOUT_S:
            self._notice("mis-timeout", f"Operation timeout: {_TYPE_NAMES[self._type]} transfer abandoned",
                         M.MAV_SEVERITY_CRITICAL)
            self.state = TransferState.IDLE
        return []

    def _for_me(self, msg: Any) -> bool:
        return (getattr(msg, "target_system", -1) == self.sysid
                and getattr(msg, "target_component", -1) in (self.compid, M.MAV_COMP_ID_MISSIONPLANNER, 0))

    # ------------------------------------------------------------------ replies

    def _sender(self, msg: Any) -> tuple[int, int]:
        return int(msg.get_srcSystem()), int(msg.get_srcComponent())

    def _ack(self, to: tuple[int, int], result: int, mission_type: int | None = None) -> Any:
        mt = self._type if mission_type is None else mission_type
        return M.MAVLink_mission_ack_message(to[0], to[1], result, mt)

    def _request(self, now_s: float) -> Any:
        self._t_sent = now_s
        cls = M.MAVLink_mission_request_int_message if self._int_mode else M.MAVLink_mission_request_message
        return cls(self._partner[0], self._partner[1], self._seq, self._type)

    def _item(self, seq: int) -> Any:
        items = self.stored[self._type]
        return item_to_msg(items[seq], self._partner[0], self._partner[1], int_mode=self._int_mode,
                           current=self._type == M.MAV_MISSION_TYPE_MISSION and seq == self.current_seq)

    # ------------------------------------------------------------------ upload

    def _on_count(self, msg: Any, now: float, link: Hashable) -> list[Any]:
        sender = self._sender(msg)
        mtype = int(msg.mission_type)
        if self.state == TransferState.GETLIST:
            self._t_recv = now
            if sender != self._partner:
                return [self._ack(sender, M.MAV_MISSION_ERROR, mtype)]
            if self._seq == 0:
                # Our first request was lost: ask again.
                return [self._request(now)]
            self._notice("mis-busy", "Mission upload refused: already receiving", M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, M.MAV_MISSION_ERROR)]
        if self.state == TransferState.SENDLIST:
            self._notice("mis-busy", "Mission upload refused: a download is running", M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, M.MAV_MISSION_ERROR, mtype)]
        self._t_recv = now
        if mtype not in MISSION_TYPES:
            return [self._ack(sender, M.MAV_MISSION_UNSUPPORTED, mtype)]
        self._partner, self._link, self._type = sender, link, mtype
        if msg.count > MAX_ITEMS[mtype]:
            self._notice("mis-space", f"Mission upload refused: {msg.count} {_TYPE_NAMES[mtype]} items, "
                         f"at most {MAX_ITEMS[mtype]}", M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, M.MAV_MISSION_NO_SPACE)]
        if msg.count == 0:
            self._store(())
            return [self._ack(sender, M.MAV_MISSION_ACCEPTED)]
        self.state = TransferState.GETLIST
        self._seq, self._count, self._buf, self._current = 0, int(msg.count), [], -1
        self._int_mode = True
        return [self._request(now)]

    def _on_item(self, msg: Any, now: float, link: Hashable) -> list[Any]:
        sender = self._sender(msg)
        if sender != self._partner:
            self._notice("mis-partner", "Mission item refused: not from the transfer's partner",
                         M.MAV_SEVERITY_CRITICAL)
            return []
        if int(msg.mission_type) != self._type:
            return [self._ack(sender, M.MAV_MISSION_ERROR)]
        if self.state == TransferState.IDLE:
            if self._seq == msg.seq + 1 and self._count == self._seq:
                # The partner missed our final ACK and sends its last item again.
                return [self._ack(sender, M.MAV_MISSION_ACCEPTED)]
            self._notice("mis-notransfer", "Mission item ignored: no transfer", M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, M.MAV_MISSION_ERROR)]
        if self.state == TransferState.SENDLIST:
            self._notice("mis-busy", "Mission item ignored: a download is running", M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, M.MAV_MISSION_ERROR)]
        self._t_recv = now
        self._int_mode = msg.get_type() == "MISSION_ITEM_INT"
        if msg.seq != self._seq:
            return []
        item = item_from_msg(msg)
        result = check_item(item, self._type)
        if result != M.MAV_MISSION_ACCEPTED:
            self.state = TransferState.IDLE
            self._notice("mis-invalid", f"Mission item {item.seq} refused: {MISSION_RESULT_NAMES[result]}",
                         M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, result)]
        self._buf.append(item)
        if item.current:
            self._current = item.seq
        self._seq += 1
        if self._seq < self._count:
            return [self._request(now)]
        self.state = TransferState.IDLE
        items = tuple(self._buf)
        if self._type == M.MAV_MISSION_TYPE_FENCE and not _polygons_whole(items):
            self._notice("mis-fence", "Geofence refused: a polygon's vertices do not match its vertex count",
                         M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, M.MAV_MISSION_ERROR)]
        if self._type == M.MAV_MISSION_TYPE_MISSION:
            self.uploaded_current = self._current
        self._store(items)
        return [self._ack(sender, M.MAV_MISSION_ACCEPTED)]

    def _store(self, items: tuple[MissionItem, ...], mission_type: int | None = None) -> None:
        mt = self._type if mission_type is None else mission_type
        self.stored[mt] = items
        self._on_change(mt)

    # ------------------------------------------------------------------ download

    def _on_request_list(self, msg: Any, now: float, link: Hashable) -> list[Any]:
        sender = self._sender(msg)
        mtype = int(msg.mission_type)
        if self.state == TransferState.SENDLIST and self._seq == self._count:
            self.state = TransferState.IDLE
        if not (self.state == TransferState.IDLE or (
                self.state == TransferState.SENDLIST and mtype == self._type and sender == self._partner)):
            self._notice("mis-busy", "Mission download request ignored, already active")
            return []
        if mtype not in MISSION_TYPES:
            return [self._ack(sender, M.MAV_MISSION_UNSUPPORTED, mtype)]
        self._t_recv = now
        self._partner, self._link, self._type = sender, link, mtype
        self._seq, self._count = 0, len(self.stored[mtype])
        self.state = TransferState.SENDLIST if self._count else TransferState.IDLE
        return [M.MAVLink_mission_count_message(sender[0], sender[1], self._count, mtype)]

    def _on_request(self, msg: Any, now: float, link: Hashable) -> list[Any]:
        sender = self._sender(msg)
        if sender != self._partner:
            self._notice("mis-partner", "Mission request refused: not from the transfer's partner",
                         M.MAV_SEVERITY_CRITICAL)
            return []
        if self.state == TransferState.IDLE:
            # PX4 stays silent: some on-screen displays send stray requests.
            return []
        if self.state == TransferState.GETLIST:
            self._notice("mis-busy", "Mission request refused: an upload is running", M.MAV_SEVERITY_CRITICAL)
            return []
        if int(msg.mission_type) != self._type:
            return []
        self._t_recv = now
        self._int_mode = msg.get_type() == "MISSION_REQUEST_INT"
        seq = int(msg.seq)
        if seq == self._seq and self._seq < self._count:
            self._seq += 1
        elif seq != self._seq - 1:
            self.state = TransferState.IDLE
            self._notice("mis-unexpected", f"Mission request refused: item {seq} was not expected",
                         M.MAV_SEVERITY_CRITICAL)
            return [self._ack(sender, M.MAV_MISSION_ERROR)]
        return [self._item(seq)]

    def _on_ack(self, msg: Any, now: float, link: Hashable) -> list[Any]:
        if self._sender(msg) != self._partner:
            return []
        if self.state == TransferState.SENDLIST and int(msg.mission_type) == self._type:
            self._t_recv = now
            self.state = TransferState.IDLE
        elif self.state == TransferState.GETLIST:
            if msg.type == M.MAV_MISSION_OPERATION_CANCELLED:
                self.state = TransferState.IDLE
            elif msg.type == M.MAV_MISSION_UNSUPPORTED:
                # The partner cannot do this form of the protocol: try the other one.
                self._int_mode = not self._int_mode
                return [self._request(now)]
        return []

    # ------------------------------------------------------------------ clear, set current

    def _on_clear_all(self, msg: Any, now: float, link: Hashable) -> list[Any]:
        sender = self._sender(msg)
        mtype = int(msg.mission_type)
        if self.state != TransferState.IDLE:
            self._notice("mis-busy", "Mission clear ignored: a transfer is running", M.MAV_SEVERITY_CRITICAL)
            return []
        if mtype == M.MAV_MISSION_TYPE_ALL:
            for t in MISSION_TYPES:
                self._store((), t)
        elif mtype in MISSION_TYPES:
            self._store((), mtype)
        else:
            return [self._ack(sender, M.MAV_MISSION_UNSUPPORTED, mtype)]
        return [self._ack(sender, M.MAV_MISSION_ACCEPTED, mtype)]

    def _on_set_current(self, msg: Any, now: float, link: Hashable) -> list[Any]:
        if self.state != TransferState.IDLE:
            self._notice("mis-busy", "Mission set current ignored: a transfer is running",
                         M.MAV_SEVERITY_CRITICAL)
        elif not self._set_current(int(msg.seq)):
            self._notice("mis-current", f"Mission set current refused: item {msg.seq} not in the mission",
                         M.MAV_SEVERITY_CRITICAL)
        return []


def _polygons_whole(items: tuple[MissionItem, ...]) -> bool:
    """True if every polygon vertex run is as long as its vertex count (same command, same count)."""
    polygon = (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
    k = 0
    while k < len(items):
        it = items[k]
        if it.command not in polygon:
            k += 1
            continue
        n = int(it.param1 + 0.5)
        run = items[k:k + n]
        if len(run) != n or any(v.command != it.command or int(v.param1 + 0.5) != n for v in run):
            return False
        k += n
    return True


_HANDLERS: dict[str, Callable[[MissionProtocol, Any, float, Hashable], list[Any]]] = {
    "MISSION_COUNT": MissionProtocol._on_count,
    "MISSION_ITEM": MissionProtocol._on_item,
    "MISSION_ITEM_INT": MissionProtocol._on_item,
    "MISSION_REQUEST_LIST": MissionProtocol._on_request_list,
    "MISSION_REQUEST": MissionProtocol._on_request,
    "MISSION_REQUEST_INT": MissionProtocol._on_request,
    "MISSION_ACK": MissionProtocol._on_ack,
    "MISSION_CLEAR_ALL": MissionProtocol._on_clear_all,
    "MISSION_SET_CURRENT": MissionProtocol._on_set_current,
}
