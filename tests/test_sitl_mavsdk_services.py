"""Real MAVSDK (4.x native) against sitl-sim in the big world: what PX4 examples rely on.

An unknown parameter fails at once with DOES_NOT_EXIST (PX4's PARAM_ERROR), not after
MAVSDK's timeout; ``gps_info`` reports the 3-D fix of GPS_RAW_INT; ``goto_location``
tens of metres from home is flown inside the big world's fence.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest
from sitl_helpers import SitlProcess, connect_autopilot, first

from protocol.frames import ned_to_geodetic
from protocol.world import load_scenario

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError, ParamResult  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FixType, FlightMode, TelemetryAsync  # noqa: E402

BIG = load_scenario("big")


async def session(port: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        system = await connect_autopilot(sdk, port)
        tel, act, par = TelemetryAsync(system), ActionAsync(system), ParamAsync(system)
        gps = await first(tel.subscribe_gps_info(), lambda g: True, 5, "gps_info")
        out["gps"] = (gps.num_satellites, gps.fix_type)
        try:
            await par.get_param_int("SENS_BOARD_ROT")
        except ParamError as exc:
            out["unknown"] = exc.result

        await first(tel.subscribe_health(), lambda h: bool(h.is_armable and h.is_global_position_ok), 15,
                    "health ok")
        await act.arm()
        await act.takeoff()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20, "Hold after takeoff")
        hx, hy, _ = BIG.spawns[0]
        o = BIG.origin
        goal_ned = (hy + 40.0, hx - 20.0, -15.0)
        lat, lon, alt = ned_to_geodetic(goal_ned, o.lat_deg, o.lon_deg, o.alt_m)
        await act.goto_location(float(lat), float(lon), float(alt), 0.0)
        pv = await first(tel.subscribe_position_velocity_ned(),
                         lambda p: math.dist((p.position.north_m, p.position.east_m, p.position.down_m),
                                             goal_ned) < 0.5, 60, "goto reached")
        out["goto_err"] = math.dist((pv.position.north_m, pv.position.east_m, pv.position.down_m), goal_ned)
        await act.land()
    return out


@pytest.mark.timeout(120)
def test_mavsdk_unknown_param_fails_fast_gps_info_and_goto_in_the_big_world() -> None:
    with SitlProcess(1, args=["--scenario", "big"], listen_offboard=False, listen_gcs=False) as sitl:
        out = asyncio.run(session(sitl.port(0)))
    # the vehicle's answer, not MAVSDK's TIMEOUT
    assert out["unknown"] == ParamResult.DOES_NOT_EXIST
    n_sat, fix = out["gps"]
    assert fix == FixType.FIX_3D and n_sat >= 6
    assert out["goto_err"] < 0.5
