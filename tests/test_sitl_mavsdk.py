"""Real MAVSDK (4.x native) flies each of three vehicles of one sitl-sim process, concurrently.

connect, health ok, get/set MIS_TAKEOFF_ALT, arm, takeoff, offboard position then
velocity, offboard stop, land, auto-disarm; reported positions match the commanded
ones within 0.2 m.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from sitl_helpers import SitlProcess, connect_autopilot, first

from protocol.frames import enu_to_ned
from protocol.world import load_scenario

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

TOL_M = 0.2




def near(pos: Any, target_ned: tuple[float, float, float]) -> float:
    return math.dist((pos.north_m, pos.east_m, pos.down_m), target_ned)


Vec3 = tuple[float, float, float]


async def fly(port: int, sysid: int, home_enu: Vec3, takeoff_alt: float) -> dict[str, Any]:
    """The whole MAVSDK flight of one vehicle; returns what it measured."""
    out: dict[str, Any] = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        system = await connect_autopilot(sdk, port, f"sysid {sysid}: MAVSDK found no autopilot")
        out["sysid"] = await system.get_system_id()
        tel, act = TelemetryAsync(system), ActionAsync(system)
        off, par = OffboardAsync(system), ParamAsync(system)

        def healthy(h: Any) -> bool:
            return bool(h.is_global_position_ok and h.is_local_position_ok and h.is_home_position_ok
                        and h.is_armable and h.is_gyrometer_calibration_ok)

        await first(tel.subscribe_health(), healthy, 15, "health ok")

        out["takeoff_alt_default"] = await act.get_takeoff_altitude()
        await act.set_takeoff_altitude(takeoff_alt)
        out["takeoff_alt_set"] = await act.get_takeoff_altitude()
        out["param_float"] = await par.get_param_float("MIS_TAKEOFF_ALT")
        out["param_int_sysid"] = await par.get_param_int("MAV_SYS_ID")

        await act.arm()
        await first(tel.subscribe_armed(), bool, 5, "armed")
        await act.takeoff()
        hx, hy, hz = home_enu
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20, "Hold after takeoff")
        pv = await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "position")
        out["alt_after_takeoff"] = -pv.position.down_m - hz

        # offboard position: 1.5 m east-ish (ENU +x) and up to 3 m; yaw north (0 deg NED)
        goal_enu = (hx + 1.5, hy, 3.0)
        goal_ned = tuple(float(c) for c in enu_to_ned(goal_enu))
        sp = PositionNedYaw(goal_ned[0], goal_ned[1], goal_ned[2], 0.0)
        await off.set_position_ned(sp)
        await off.start()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5, "OFFBOARD")

        async def stream(make: Callable[[], Awaitable[None]], stop: asyncio.Event) -> None:
            while not stop.is_set():
                await make()
                await asyncio.sleep(0.05)

        stop_pos = asyncio.Event()
        streamer = asyncio.create_task(stream(lambda: off.set_position_ned(sp), stop_pos))
        p = await first(tel.subscribe_position_velocity_ned(),
                        lambda p: near(p.position, goal_ned) < 0.05 and abs(p.velocity.north_m_s) < 0.05, 20,
                        "offboard position reached")
        out["pos_err"] = near(p.position, goal_ned)
        stop_pos.set()
        await streamer

        # offboard velocity: 0.5 m/s north for a while, then stop and check the reported speed
        vel = VelocityNedYaw(0.5, 0.0, 0.0, 0.0)
        stop_vel = asyncio.Event()
        streamer = asyncio.create_task(stream(lambda: off.set_velocity_ned(vel), stop_vel))
        pv = await first(tel.subscribe_position_velocity_ned(),
                         lambda p: p.position.north_m > goal_ned[0] + 0.8, 15, "moving north at 0.5 m/s")
        out["vel_north"] = pv.velocity.north_m_s
        out["vel_east_down"] = (pv.velocity.east_m_s, pv.velocity.down_m_s)
        stop_vel.set()
        await streamer
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await off.stop()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5, "Hold after stop")

        await act.land()
        await first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 30, "on the ground")
        await first(tel.subscribe_armed(), lambda a: not a, 10, "auto-disarm")
        pv = await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "position on the ground")
        out["landed_down"] = pv.position.down_m
    return out


@pytest.mark.timeout(120)
def test_mavsdk_flies_three_vehicles_concurrently() -> None:
    scn = load_scenario("paper")
    with SitlProcess(3, listen_offboard=False, listen_gcs=False) as sitl:
        async def main() -> list[dict[str, Any]]:
            return await asyncio.gather(*(
                fly(sitl.port(k), k + 1, tuple(scn.spawns[k]), 2.0 + 0.5 * k) for k in range(3)))

        results = asyncio.run(main())
        code = sitl.stop()
    assert code == 0
    for k, r in enumerate(results):
        print(f"sysid {k + 1}: takeoff alt {r['alt_after_takeoff']:.3f} m, offboard position error "
              f"{r['pos_err']:.3f} m, north speed {r['vel_north']:.3f} m/s, down {r['landed_down']:.3f} m")
        assert r["sysid"] == k + 1
        assert r["takeoff_alt_default"] == pytest.approx(2.5)
        assert r["takeoff_alt_set"] == pytest.approx(2.0 + 0.5 * k)
        assert r["param_float"] == pytest.approx(2.0 + 0.5 * k)
        assert r["param_int_sysid"] == k + 1
        assert r["alt_after_takeoff"] == pytest.approx(2.0 + 0.5 * k, abs=TOL_M)
        assert r["pos_err"] <= TOL_M
        assert r["vel_north"] == pytest.approx(0.5, abs=0.1)
        assert all(abs(v) < 0.1 for v in r["vel_east_down"])
        assert abs(r["landed_down"]) < 0.05
