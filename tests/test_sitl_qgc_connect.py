"""QGroundControl's connect sequence replayed with pymavlink: every request answered within QGC's patience.

What QGroundControl sends to a vehicle it has just heard (repository
mavlink/qgroundcontrol), step by step, with where each step comes from:

1. HEARTBEAT at 1 Hz as a ground station (``MAV_TYPE_GCS``, ``MAV_AUTOPILOT_INVALID``),
   sysid 255, component ``MAV_COMP_ID_MISSIONPLANNER`` (190): ``src/Vehicle/Vehicle.cc``
   (the GCS heartbeat timer), and the vehicle is created from the autopilot's
   heartbeat (component 1) by ``MultiVehicleManager``.
2. ``src/Vehicle/InitialConnectStateMachine.cc``, its states in order:
   ``_stateRequestAutopilotVersion`` (MAV_CMD_REQUEST_MESSAGE AUTOPILOT_VERSION; the
   capability bits decide whether the geofence and rally steps run),
   ``_stateRequestProtocolVersion`` (REQUEST_MESSAGE PROTOCOL_VERSION),
   ``_stateRequestStandardModes`` (REQUEST_MESSAGE AVAILABLE_MODES, ``StandardModes``),
   ``_stateRequestCompInfo`` (REQUEST_MESSAGE COMPONENT_METADATA, then
   COMPONENT_INFORMATION, ``ComponentInformationManager``),
   ``_stateRequestParameters`` (``ParameterManager::refreshAllParameters``:
   PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by index for what is missing),
   ``_stateRequestMission``, ``_stateRequestGeoFence``, ``_stateRequestRallyPoints``
   (``PlanManager::loadFromVehicle`` for MAV_MISSION_TYPE_MISSION, _FENCE, _RALLY:
   MISSION_REQUEST_LIST, MISSION_REQUEST_INT per item, MISSION_ACK).
3. ``Vehicle::_parametersReady`` sends SYSTEM_TIME twice (no answer expected).
4. Home: QGC takes HOME_POSITION from the vehicle's stream; the replay also
   asks for it (MAV_CMD_GET_HOME_POSITION and REQUEST_MESSAGE HOME_POSITION), as
   ground stations do.

Patience, as QGC has it: a command is sent up to 3 times (``Vehicle``'s
``_mavCommandMaxRetryCount``) and waits 1 s for its COMMAND_ACK each time (the
``_mavCommandAckTimeoutMSecs`` of the versions read); a plan transfer waits
1.5 s (``PlanManager::_ackTimeoutMilliseconds``) and tries 5 times
(``_maxRetryCount``). A request counts as answered when its answer comes within
those tries; the test fails on the first one QGC would report as timed out. An
answer may be a refusal (COMMAND_ACK DENIED for a message the vehicle does not
have, as PROTOCOL_VERSION: pymavlink's common dialect cannot encode it): QGC
moves on after a refusal, only a silence is an error.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from sitl_helpers import MAV, SitlProcess, heartbeat_of, recv_until

from protocol.frames import enu_to_ned, ned_to_geodetic
from protocol.world import load_scenario

QGC_SYSID = 255
QGC_COMPID = MAV.MAV_COMP_ID_MISSIONPLANNER
CMD_TIMEOUT_S, CMD_TRIES = 1.0, 3
PLAN_TIMEOUT_S, PLAN_TRIES = 1.5, 5
PARAM_TIMEOUT_S = 3.0
SCN = load_scenario("paper")


class QgcReplay:
    """One QGC-like ground station on a pymavlink connection: QGC's requests, with QGC's retries."""

    def __init__(self, conn: Any, sysid: int) -> None:
        self.c = conn
        self.sysid = sysid
        self._next_hb = 0.0

    def heartbeat(self) -> None:
        """The 1 Hz GCS heartbeat, sent whenever one is due (called while waiting)."""
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.c.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE)

    def ask(self, what: str, send: Callable[[], None], types: str | list[str], cond: Callable[[Any], bool],
            timeout: float, tries: int) -> Any:
        """Send, wait ``timeout`` s for an answer, resend up to ``tries`` times in all; the answer."""
        for _ in range(tries):
            send()
            m = recv_until(self.c, types, lambda m: m.get_srcSystem() == self.sysid and cond(m),
                           timeout=timeout, each=self.heartbeat)
            if m is not None:
                return m
        pytest.fail(f"{what}: unanswered after {tries} tries of {timeout} s (QGC would report a timeout)")

    def command(self, what: str, cmd: int, *params: float) -> Any:
        """COMMAND_LONG (QGC's unused parameters are 0); its COMMAND_ACK."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        return self.ask(what, lambda: self.c.mav.command_long_send(self.sysid, 1, cmd, 0, *p), "COMMAND_ACK",
                        lambda m: m.command == cmd, CMD_TIMEOUT_S, CMD_TRIES)

    def request_message(self, what: str, msg_id: int, reply: str | None) -> Any:
        """REQUEST_MESSAGE: the COMMAND_ACK, then (if ACCEPTED and ``reply``) the message itself."""
        ack = self.command(what, MAV.MAV_CMD_REQUEST_MESSAGE, msg_id)
        if ack.result != MAV.MAV_RESULT_ACCEPTED or reply is None:
            return ack
        m = recv_until(self.c, reply, lambda m: m.get_srcSystem() == self.sysid, timeout=CMD_TIMEOUT_S,
                       each=self.heartbeat)
        assert m is not None, f"{what}: ACCEPTED but no {reply} followed"
        return m

    def parameters(self) -> dict[int, Any]:
        """PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by index for every one missing."""
        got: dict[int, Any] = {}
        first = self.ask("PARAM_REQUEST_LIST", lambda: self.c.mav.param_request_list_send(self.sysid, 1),
                         "PARAM_VALUE", lambda m: True, PARAM_TIMEOUT_S, CMD_TRIES)
        got[first.param_index] = first
        count = first.param_count
        deadline = time.monotonic() + PARAM_TIMEOUT_S
        while len(got) < count and time.monotonic() < deadline:
            m = recv_until(self.c, "PARAM_VALUE", lambda m: m.get_srcSystem() == self.sysid, timeout=0.2,
                           each=self.heartbeat)
            if m is not None:
                got[m.param_index] = m
        for idx in sorted(set(range(count)) - set(got)):
            got[idx] = self.ask(f"PARAM_REQUEST_READ {idx}",
                                lambda i=idx: self.c.mav.param_request_read_send(self.sysid, 1, b"", i),
                                "PARAM_VALUE", lambda m, i=idx: m.param_index == i, PARAM_TIMEOUT_S,
                                CMD_TRIES)
        return got

    def plan(self, mission_type: int) -> list[Any]:
        """``PlanManager::loadFromVehicle`` for one list type: its items, the transfer ACKed."""
        name = {0: "mission", 1: "geofence", 2: "rally"}[mission_type]
        cnt = self.ask(f"{name} MISSION_REQUEST_LIST",
                       lambda: self.c.mav.mission_request_list_send(self.sysid, 1, mission_type),
                       "MISSION_COUNT", lambda m: m.mission_type == mission_type, PLAN_TIMEOUT_S, PLAN_TRIES)
        items = []
        for seq in range(cnt.count):
            items.append(self.ask(
                f"{name} MISSION_REQUEST_INT {seq}",
                lambda s=seq: self.c.mav.mission_request_int_send(self.sysid, 1, s, mission_type),
                "MISSION_ITEM_INT", lambda m, s=seq: m.seq == s and m.mission_type == mission_type,
                PLAN_TIMEOUT_S, PLAN_TRIES))
        self.c.mav.mission_ack_send(self.sysid, 1, MAV.MAV_MISSION_ACCEPTED, mission_type)
        return items


def _waypoint(seq: int, x: float, y: float) -> Any:
    o = SCN.origin
    lat, lon, _ = ned_to_geodetic(enu_to_ned((x, y, 0.0)), o.lat_deg, o.lon_deg, o.alt_m)
    return MAV.MAVLink_mission_item_int_message(1, 1, seq, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                MAV.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, math.nan,
                                                round(float(lat) * 1e7), round(float(lon) * 1e7), 3.0, 0)


def _upload(c: Any, items: list[Any]) -> None:
    """A mission left on the vehicle by an earlier ground station, so QGC has items to download."""
    c.mav.mission_count_send(1, 1, len(items), 0)
    while True:
        m = recv_until(c, ["MISSION_REQUEST_INT", "MISSION_ACK"], timeout=2.0)
        assert m is not None, "mission upload before the replay stalled"
        if m.get_type() == "MISSION_ACK":
            assert m.type == MAV.MAV_MISSION_ACCEPTED
            return
        c.mav.send(items[m.seq])


@pytest.fixture()
def sitl() -> Iterator[SitlProcess]:
    with SitlProcess(1, listen_offboard=False, listen_gcs=True) as s:
        assert heartbeat_of(s.gcs, 1, timeout=15) is not None, "no heartbeat on the GCS link"
        yield s


@pytest.mark.timeout(120)
def test_qgc_connect_sequence_is_answered(sitl: SitlProcess) -> None:
    c = sitl.gcs
    _upload(c, [_waypoint(0, 4.0, 2.0), _waypoint(1, 6.0, 0.0)])
    c.mav.srcSystem, c.mav.srcComponent = QGC_SYSID, QGC_COMPID
    q = QgcReplay(c, 1)
    q.heartbeat()
    hb = heartbeat_of(c, 1, timeout=3, each=q.heartbeat)
    assert hb is not None

    av = q.request_message("AUTOPILOT_VERSION", MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION, "AUTOPILOT_VERSION")
    caps = av.capabilities
    for bit in (MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT, MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
                MAV.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY, MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
        assert caps & bit, f"capability bit {bit} missing: QGC would skip a step or fall back"
    q.request_message("PROTOCOL_VERSION", 300, None)
    q.request_message("AVAILABLE_MODES", 435, None)
    q.request_message("COMPONENT_METADATA", 397, None)
    q.request_message("COMPONENT_INFORMATION", 395, None)

    params = q.parameters()
    count = next(iter(params.values())).param_count
    assert sorted(params) == list(range(count))
    names = {params[i].param_id for i in params}
    assert {"MIS_TAKEOFF_ALT", "MAV_SYS_ID", "NAV_ACC_RAD", "GF_ACTION"} <= names

    mission = q.plan(MAV.MAV_MISSION_TYPE_MISSION)
    assert [m.seq for m in mission] == [0, 1]
    assert q.plan(MAV.MAV_MISSION_TYPE_FENCE) == []
    assert q.plan(MAV.MAV_MISSION_TYPE_RALLY) == []

    unix_us = int(time.time() * 1e6)
    for _ in range(2):
        c.mav.system_time_send(unix_us, 0)

    ack = q.command("GET_HOME_POSITION", MAV.MAV_CMD_GET_HOME_POSITION)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    home = q.request_message("HOME_POSITION", MAV.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION")
    assert home.get_type() == "HOME_POSITION"
    # The vehicle's streams QGC shows go on after the sequence.
    for t in ("SYS_STATUS", "GLOBAL_POSITION_INT", "MISSION_CURRENT", "EXTENDED_SYS_STATE"):
        seen = recv_until(c, t, lambda m: m.get_srcSystem() == 1, timeout=3.0, each=q.heartbeat)
        assert seen is not None, f"no {t} after the connect sequence"
