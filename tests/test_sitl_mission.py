"""The mission protocol of sitl-sim as PX4 answers it, and missions flown, over real UDP loopback.

pymavlink (one sitl-sim process, vehicle 1 on the ground): upload, download and
clear of every list type, the legacy MISSION_REQUEST, the refusals (too many
items, unsupported frame, unknown command, out-of-range and garbage items, a
busy manager) each with its MAV_MISSION_RESULT, a wrong sequence number
re-requested, a silent partner given up on after PX4's 5 s, MISSION_CURRENT.

The native MAVSDK 4.x binding (a process of its own): a five-item mission
uploaded, downloaded back equal, flown with pause and resume to its landing,
progress reported to the end; a geofence uploaded with the geofence plugin, a
mission item outside it refused at start; clear.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import pytest
from sitl_helpers import MAV, SitlProcess, connect_autopilot, first, heartbeat_of, recv_until

from protocol.frames import enu_to_ned, ned_to_geodetic
from protocol.world import load_scenario

SCN = load_scenario("paper")
HOME = tuple(SCN.spawns[0])
MISSION, FENCE, RALLY = MAV.MAV_MISSION_TYPE_MISSION, MAV.MAV_MISSION_TYPE_FENCE, MAV.MAV_MISSION_TYPE_RALLY
REL_INT = MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def lat_lon_e7(x_enu: float, y_enu: float) -> tuple[int, int]:
    """degE7 latitude and longitude of a fleet-frame point (ENU, m)."""
    o = SCN.origin
    lat, lon, _ = ned_to_geodetic(enu_to_ned((x_enu, y_enu, 0.0)), o.lat_deg, o.lon_deg, o.alt_m)
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


def item(seq: int, command: int, x: int, y: int, z: float, *, mission_type: int = MISSION,
         frame: int = REL_INT, params: Sequence[float] = (0.0, 0.0, 0.0, math.nan)) -> Any:
    """A MISSION_ITEM_INT for vehicle 1."""
    p = list(params) + [0.0] * (4 - len(params))
    return MAV.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, 1, *p, x, y, z, mission_type)


def waypoints(n: int) -> list[Any]:
    pts = [(HOME[0] + 2.0 * k, HOME[1] - 1.0 * k) for k in range(n)]
    return [item(k, MAV.MAV_CMD_NAV_WAYPOINT, *lat_lon_e7(*p), 3.0) for k, p in enumerate(pts)]


def fence_items() -> list[Any]:
    square = [(-14.0, -14.0), (14.0, -14.0), (14.0, 14.0), (-14.0, 14.0)]
    out = [item(k, MAV.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, *lat_lon_e7(*p), 0.0, mission_type=FENCE,
                params=(4, 0, 0, 0)) for k, p in enumerate(square)]
    out.append(item(4, MAV.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, *lat_lon_e7(-6.0, 0.0), 0.0,
                    mission_type=FENCE, params=(2.5, 0, 0, 0)))
    return out


def rally_items() -> list[Any]:
    return [item(k, MAV.MAV_CMD_NAV_RALLY_POINT, *lat_lon_e7(*p), 5.0, mission_type=RALLY)
            for k, p in enumerate([(5.0, 5.0), (-5.0, 5.0)])]


@pytest.fixture(scope="module")
def sitl() -> Iterator[SitlProcess]:
    with SitlProcess(1, listen_gcs=False) as s:
        assert heartbeat_of(s.conns[0], 1, timeout=15) is not None, "no heartbeat from sysid 1"
        yield s


def mission_msg(c: Any, types: str | list[str], timeout: float = 2.0,
                cond: Callable[[Any], bool] = lambda m: True) -> Any:
    return recv_until(c, types, cond, timeout=timeout)


def upload(c: Any, items: Sequence[Any], mission_type: int, count: int | None = None) -> Any:
    """MISSION_COUNT, then each requested item; the MISSION_ACK that ends it (None: none came)."""
    c.mav.mission_count_send(1, 1, len(items) if count is None else count, mission_type)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        m = mission_msg(c, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
        if m is None:
            return None
        if m.get_type() == "MISSION_ACK":
            return m
        assert m.mission_type == mission_type
        c.mav.send(items[m.seq])
    return None


def download(c: Any, mission_type: int, legacy: bool = False) -> list[Any] | None:
    """MISSION_REQUEST_LIST, then each item (MISSION_REQUEST_INT, or MISSION_REQUEST if ``legacy``)."""
    c.mav.mission_request_list_send(1, 1, mission_type)
    cnt = mission_msg(c, "MISSION_COUNT", cond=lambda m: m.mission_type == mission_type)
    if cnt is None:
        return None
    want = "MISSION_ITEM" if legacy else "MISSION_ITEM_INT"
    got = []
    for seq in range(cnt.count):
        send = c.mav.mission_request_send if legacy else c.mav.mission_request_int_send
        send(1, 1, seq, mission_type)
        m = mission_msg(c, want, cond=lambda m, s=seq: m.seq == s)
        if m is None:
            return None
        got.append(m)
    if cnt.count:
        c.mav.mission_ack_send(1, 1, MAV.MAV_MISSION_ACCEPTED, mission_type)
    return got


def fields(m: Any) -> tuple[Any, ...]:
    return (m.seq, m.frame, m.command, m.autocontinue, m.param1, m.param2, m.param3, m.x, m.y, m.z,
            m.mission_type)


def same(a: Sequence[Any], b: Sequence[Any]) -> bool:
    def norm(t: tuple[Any, ...]) -> tuple[Any, ...]:
        return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in t)

    return [norm(fields(x)) for x in a] == [norm(fields(y)) for y in b]


# --------------------------------------------------------------------------- pymavlink: the protocol


@pytest.mark.timeout(60)
def test_every_list_type_uploads_downloads_and_clears(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    for mtype, items in ((MISSION, waypoints(3)), (FENCE, fence_items()), (RALLY, rally_items())):
        ack = upload(c, items, mtype)
        assert ack is not None and ack.type == MAV.MAV_MISSION_ACCEPTED and ack.mission_type == mtype
        back = download(c, mtype)
        assert back is not None and same(back, items), f"type {mtype}: downloaded list differs"
    # The legacy request gets the legacy item, in float degrees and the float frame.
    legacy = download(c, RALLY, legacy=True)
    assert legacy is not None and len(legacy) == 2
    assert legacy[0].frame == MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert legacy[0].x == pytest.approx(rally_items()[0].x / 1e7, abs=1e-5)
    for mtype in (MISSION, FENCE):
        c.mav.mission_clear_all_send(1, 1, mtype)
        ack = mission_msg(c, "MISSION_ACK")
        assert ack is not None and ack.type == MAV.MAV_MISSION_ACCEPTED and ack.mission_type == mtype
        assert download(c, mtype) == []
    assert len(download(c, RALLY) or []) == 2
    c.mav.mission_clear_all_send(1, 1, MAV.MAV_MISSION_TYPE_ALL)
    assert mission_msg(c, "MISSION_ACK").type == MAV.MAV_MISSION_ACCEPTED
    assert download(c, RALLY) == []
    ack = upload(c, [], MISSION)
    assert ack is not None and ack.type == MAV.MAV_MISSION_ACCEPTED


@pytest.mark.timeout(60)
def test_refusals_carry_pxs_mission_results(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    wp = lat_lon_e7(HOME[0], HOME[1])
    for mtype, too_many in ((MISSION, 501), (FENCE, 65), (RALLY, 9)):
        ack = upload(c, [], mtype, count=too_many)
        assert ack is not None and ack.type == MAV.MAV_MISSION_NO_SPACE, mtype
    cases = [
        ("local frame", item(0, MAV.MAV_CMD_NAV_WAYPOINT, 0, 0, 3.0, frame=MAV.MAV_FRAME_LOCAL_NED),
         MISSION, MAV.MAV_MISSION_UNSUPPORTED_FRAME),
        ("terrain frame", item(0, MAV.MAV_CMD_NAV_WAYPOINT, *wp, 3.0, frame=MAV.MAV_FRAME_GLOBAL_TERRAIN_ALT),
         MISSION, MAV.MAV_MISSION_UNSUPPORTED_FRAME),
        ("unknown command", item(0, 12345, *wp, 3.0), MISSION, MAV.MAV_MISSION_UNSUPPORTED),
        ("latitude", item(0, MAV.MAV_CMD_NAV_WAYPOINT, 95 * 10**7, wp[1], 3.0), MISSION,
         MAV.MAV_MISSION_INVALID_PARAM5_X),
        ("longitude", item(0, MAV.MAV_CMD_NAV_WAYPOINT, wp[0], -181 * 10**7, 3.0), MISSION,
         MAV.MAV_MISSION_INVALID_PARAM6_Y),
        ("altitude", item(0, MAV.MAV_CMD_NAV_WAYPOINT, *wp, math.nan), MISSION,
         MAV.MAV_MISSION_INVALID_PARAM7),
        ("fence item in a mission", item(0, MAV.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, *wp, 0.0, params=(5,)),
         MISSION, MAV.MAV_MISSION_ERROR),
        ("two-vertex polygon", item(0, MAV.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, *wp, 0.0,
                                    mission_type=FENCE, params=(2,)), FENCE, MAV.MAV_MISSION_ERROR),
        ("negative radius", item(0, MAV.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, *wp, 0.0, mission_type=FENCE,
                                 params=(-1.0,)), FENCE, MAV.MAV_MISSION_INVALID_PARAM1),
        ("waypoint as rally point", item(0, MAV.MAV_CMD_NAV_WAYPOINT, *wp, 3.0, mission_type=RALLY), RALLY,
         MAV.MAV_MISSION_UNSUPPORTED),
    ]
    for what, it, mtype, code in cases:
        ack = upload(c, [it], mtype)
        assert ack is not None, what
        assert ack.type == code, f"{what}: got {ack.type}, want {code}"
    c.mav.mission_count_send(1, 1, 1, 7)
    ack = mission_msg(c, "MISSION_ACK")
    assert ack is not None and ack.type == MAV.MAV_MISSION_UNSUPPORTED
    # A polygon whose vertices do not add up is refused whole, at the end.
    poly = fence_items()[:3]
    ack = upload(c, poly, FENCE)
    assert ack is not None and ack.type == MAV.MAV_MISSION_ERROR
    assert download(c, FENCE) == []


@pytest.mark.timeout(60)
def test_wrong_sequence_is_requested_again_and_busy_is_refused(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    items = waypoints(2)
    c.mav.mission_count_send(1, 1, 2, MISSION)
    req = mission_msg(c, "MISSION_REQUEST_INT")
    assert req is not None and req.seq == 0
    c.mav.send(items[1])
    again = mission_msg(c, "MISSION_REQUEST_INT")
    assert again is not None and again.seq == 0, "a wrong sequence number is ignored and re-requested"
    # Another component while the upload runs: ERROR, and the upload goes on.
    own = c.mav.srcComponent
    c.mav.srcComponent = 191
    try:
        c.mav.mission_count_send(1, 1, 1, MISSION)
        ack = mission_msg(c, "MISSION_ACK", cond=lambda m: m.target_component == 191)
    finally:
        c.mav.srcComponent = own
    assert ack is not None and ack.type == MAV.MAV_MISSION_ERROR
    for seq in (0, 1):
        c.mav.send(items[seq])
        m = mission_msg(c, ["MISSION_REQUEST_INT", "MISSION_ACK"],
                        cond=lambda m, s=seq: m.get_type() == "MISSION_ACK" or m.seq == s + 1)
        assert m is not None
    assert m.get_type() == "MISSION_ACK" and m.type == MAV.MAV_MISSION_ACCEPTED
    # The last item sent again (our ACK lost): the vehicle ACKs again.
    c.mav.send(items[1])
    dup = mission_msg(c, "MISSION_ACK")
    assert dup is not None and dup.type == MAV.MAV_MISSION_ACCEPTED
    # An item with no transfer running: ERROR.
    c.mav.send(items[0])
    ack = mission_msg(c, "MISSION_ACK")
    assert ack is not None and ack.type == MAV.MAV_MISSION_ERROR
    # A download request out of order ends the download with ERROR.
    c.mav.mission_request_list_send(1, 1, MISSION)
    assert mission_msg(c, "MISSION_COUNT") is not None
    c.mav.mission_request_int_send(1, 1, 1, MISSION)
    ack = mission_msg(c, "MISSION_ACK")
    assert ack is not None and ack.type == MAV.MAV_MISSION_ERROR


@pytest.mark.timeout(60)
def test_silent_partner_mid_upload_is_given_up_and_the_old_list_kept(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    old = rally_items()
    assert upload(c, old, RALLY).type == MAV.MAV_MISSION_ACCEPTED
    new = [item(k, MAV.MAV_CMD_NAV_RALLY_POINT, *lat_lon_e7(1.0 * k, 0.0), 4.0, mission_type=RALLY)
           for k in range(3)]
    c.mav.mission_count_send(1, 1, 3, RALLY)
    req = mission_msg(c, "MISSION_REQUEST_INT")
    assert req is not None and req.seq == 0
    c.mav.send(new[0])
    # Silence: the vehicle asks for item 1 again and again (every 0.25 s), then gives up (5 s).
    # One read of both types: a read filtered on one type drops the other's frames.
    repeats: list[Any] = []
    text = None
    deadline = time.monotonic() + 10.0
    while text is None and time.monotonic() < deadline:
        m = c.recv_match(type=["MISSION_REQUEST_INT", "STATUSTEXT"], blocking=True, timeout=0.1)
        if m is None:
            continue
        if m.get_type() == "MISSION_REQUEST_INT":
            repeats.append(m)
        elif "Operation timeout" in (m.text if isinstance(m.text, str) else m.text.decode(errors="replace")):
            text = m.text
    assert text is not None, "the vehicle never gave the transfer up"
    assert len(repeats) >= 2 and all(m.seq == 1 for m in repeats)
    back = download(c, RALLY)
    assert back is not None and same(back, old), "the list from before the abandoned upload is kept"


@pytest.mark.timeout(60)
def test_garbage_items_are_answered_never_crash(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    rng = random.Random(20)
    answered = 0
    for _ in range(40):
        mtype = rng.choice([MISSION, FENCE, RALLY])
        n = rng.randint(1, 3)
        items = [MAV.MAVLink_mission_item_int_message(
            1, 1, k, rng.choice([0, 1, 2, 3, 5, 6, 10, 99]), rng.choice([16, 17, 19, 20, 21, 22, 5001, 5003,
                                                                           5100, 178, 0, 65535]),
            rng.randint(0, 2), rng.randint(0, 1),
            *(rng.choice([0.0, -1.0, 3.0, 1e30, math.nan, math.inf]) for _ in range(4)),
            rng.randint(-2**31, 2**31 - 1), rng.randint(-2**31, 2**31 - 1),
            rng.choice([0.0, 3.0, -1e9, math.nan]), mtype) for k in range(n)]
        ack = upload(c, items, mtype)
        assert ack is not None, "every upload ends in a MISSION_ACK"
        answered += 1
    assert answered == 40
    assert heartbeat_of(c, 1, timeout=3) is not None
    assert download(c, MISSION) is not None


@pytest.mark.timeout(30)
def test_mission_current_is_streamed(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    assert upload(c, waypoints(3), MISSION).type == MAV.MAV_MISSION_ACCEPTED
    cur = mission_msg(c, "MISSION_CURRENT", timeout=3.0, cond=lambda m: m.total == 3)
    assert cur is not None and cur.seq == 0 and cur.mission_state == MAV.MISSION_STATE_NOT_STARTED
    c.mav.command_long_send(1, 1, MAV.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 2, 0, 0, 0, 0, 0, 0)
    ack = mission_msg(c, "COMMAND_ACK", cond=lambda m: m.command == MAV.MAV_CMD_DO_SET_MISSION_CURRENT)
    assert ack is not None and ack.result == MAV.MAV_RESULT_ACCEPTED
    assert mission_msg(c, "MISSION_CURRENT", timeout=3.0, cond=lambda m: m.seq == 2) is not None
    c.mav.command_long_send(1, 1, MAV.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 3, 0, 0, 0, 0, 0, 0)
    ack = mission_msg(c, "COMMAND_ACK", cond=lambda m: m.command == MAV.MAV_CMD_DO_SET_MISSION_CURRENT)
    assert ack is not None and ack.result == MAV.MAV_RESULT_DENIED
    c.mav.mission_clear_all_send(1, 1, MISSION)
    assert mission_msg(c, "MISSION_CURRENT", timeout=3.0, cond=lambda m: m.total == 0xFFFF) is not None


# --------------------------------------------------------------------------- MAVSDK: missions flown

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.geofence import Circle, FenceType, GeofenceAsync, GeofenceData, Point, Polygon  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402


def lat_lon(x_enu: float, y_enu: float) -> tuple[float, float]:
    la, lo = lat_lon_e7(x_enu, y_enu)
    return la / 1e7, lo / 1e7


def mission_item(x: float, y: float, alt: float, action: Any, loiter_s: float = math.nan) -> MissionItem:
    la, lo = lat_lon(x, y)
    return MissionItem(la, lo, alt, math.nan, False, math.nan, math.nan, MissionItem.CameraAction.NONE,
                       loiter_s, math.nan, 0.5, math.nan, math.nan, action)


@pytest.mark.timeout(180)
def test_mavsdk_flies_a_five_item_mission_with_pause_and_resume() -> None:
    hx, hy, _ = HOME
    va = MissionItem.VehicleAction
    items = [
        mission_item(hx, hy, 3.0, va.TAKEOFF),
        mission_item(hx + 3.0, hy, 3.0, va.NONE),
        mission_item(hx + 3.0, hy - 3.0, 3.5, va.NONE, loiter_s=1.0),
        mission_item(hx, hy - 3.0, 3.0, va.NONE),
        mission_item(hx, hy, 3.0, va.LAND),
    ]
    outside = mission_item(-6.0, 0.0, 3.0, va.NONE)  # in the exclusion circle uploaded below

    async def main(port: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as sdk:
            system = await connect_autopilot(sdk, port)
            tel, act, mis, geo = TelemetryAsync(system), ActionAsync(system), MissionAsync(system), \
                GeofenceAsync(system)
            await first(tel.subscribe_health(), lambda h: bool(h.is_armable and h.is_home_position_ok), 15,
                        "health ok")

            fence = GeofenceData(
                [Polygon([Point(*lat_lon(x, y)) for x, y in [(-14, -14), (14, -14), (14, 14), (-14, 14)]],
                         FenceType.INCLUSION)],
                [Circle(Point(*lat_lon(-6.0, 0.0)), 2.5, FenceType.EXCLUSION)])
            await geo.upload_geofence(fence)
            back = await geo.download_geofence()
            out["fence_polygons"] = len(back.polygons)
            out["fence_circles"] = [c.radius for c in back.circles]

            await mis.upload_mission(MissionPlan([*items[:2], outside]))
            try:
                await mis.start_mission()
                out["outside_started"] = True
            except Exception as exc:
                out["outside_started"] = False
                out["outside_error"] = str(exc)

            await mis.upload_mission(MissionPlan(items))
            down = await mis.download_mission()
            out["down"] = down.mission_items

            await act.arm()
            await mis.start_mission()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION, 5, "MISSION mode")
            at = await first(mis.subscribe_mission_progress(), lambda p: p.current >= 2, 40, "item 2 current")
            await mis.pause_mission()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5, "Hold (paused)")
            out["paused_at"] = at.current
            await mis.start_mission()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION, 5, "resumed")
            last = await first(mis.subscribe_mission_progress(), lambda p: p.current == p.total, 90,
                               "mission progress to the end")
            out["progress_end"] = (last.current, last.total)
            out["finished"] = await mis.is_mission_finished()
            await first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 30, "landed")
            await first(tel.subscribe_armed(), lambda a: not a, 15, "auto-disarm")
            pv = await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "position")
            out["landed_ne"] = (pv.position.north_m, pv.position.east_m)

            await mis.clear_mission()
            out["after_clear"] = (await mis.download_mission()).mission_items
            await geo.clear_geofence()
        return out

    with SitlProcess(1, listen_offboard=False, listen_gcs=False) as sitl:
        res = asyncio.run(main(sitl.port(0)))
    assert res["fence_polygons"] == 1 and res["fence_circles"] == [pytest.approx(2.5)]
    assert res["outside_started"] is False, "a mission crossing the uploaded fence must not start"
    assert len(res["down"]) == 5
    for up, got in zip(items, res["down"], strict=True):
        assert got.latitude_deg == pytest.approx(up.latitude_deg, abs=1e-7)
        assert got.longitude_deg == pytest.approx(up.longitude_deg, abs=1e-7)
        assert got.relative_altitude_m == pytest.approx(up.relative_altitude_m, abs=1e-3)
        assert got.vehicle_action == up.vehicle_action
    assert res["paused_at"] >= 2
    assert res["progress_end"] == (5, 5) and res["finished"]
    home_ned = enu_to_ned(HOME)
    assert math.dist(res["landed_ne"], (float(home_ned[0]), float(home_ned[1]))) < 0.6
    assert res["after_clear"] == []
