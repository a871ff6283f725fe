"""Return (AUTO.RTL) to the closest safe point: home or an uploaded rally point, as PX4's RTL_TYPE 0.

In process: the autopilot of one vehicle (``sitl_sim.autopilot.Autopilot``) flies the simulated
quadrotor of ``sitl_sim.lockstep.LockstepSim`` through ``sitl_sim.fleet.AutopilotFleet``, as
``sitl-sim``'s node does; the rally points uploaded through the mission protocol's own messages
(docs/architecture.md, "sitl-sim").
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from sitl_helpers import MAV

from protocol.world import load_scenario
from sitl_sim.autopilot import Autopilot, AutopilotConfig
from sitl_sim.fleet import AutopilotFleet
from sitl_sim.lockstep import LockstepSim, SimConfig

SCN = load_scenario("paper")
DT = 0.01
GCS = MAV.MAVLink(None, srcSystem=255, srcComponent=190)
RALLY = MAV.MAV_MISSION_TYPE_RALLY


class Flight:
    """One autopilot flying one simulated vehicle, stepped by hand."""

    def __init__(self) -> None:
        self.sim = LockstepSim(SimConfig(n_vehicles=1, scenario=SCN, seed=3))
        home = tuple(float(c) for c in self.sim.pos_enu[0])
        # Above the paper world's boxes but the 8 m one: a straight path over them.
        cfg = dataclasses.replace(AutopilotConfig.from_scenario(SCN, 1, home), takeoff_alt_m=6.0)
        self.ap = Autopilot(cfg)
        self.fleet = AutopilotFleet(self.sim, [self.ap])
        self.replies: list[Any] = []

    def send(self, msg: Any) -> list[Any]:
        msg.pack(GCS)  # as if received: the header's source fields set
        out = self.ap.handle(msg, self.sim.t)
        self.replies += out
        return out

    def command(self, cmd: int, *params: float) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        acks = [r for r in self.send(MAV.MAVLink_command_long_message(1, 1, cmd, 0, *p))
                if r.get_type() == "COMMAND_ACK"]
        return int(acks[0].result)

    def step(self) -> None:
        self.fleet.step(DT)

    def until(self, cond: Any, max_s: float, what: str) -> None:
        t_end = self.sim.t + max_s
        while not cond():
            assert self.sim.t < t_end, f"{what}: not within {max_s} s of simulated time"
            self.step()

    def upload_rally(self, points_enu: list[tuple[float, float]]) -> None:
        items = []
        for k, (x, y) in enumerate(points_enu):
            lat, lon, _ = SCN.origin.geodetic((x, y, 0.0))
            items.append(MAV.MAVLink_mission_item_int_message(
                1, 1, k, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV.MAV_CMD_NAV_RALLY_POINT, 0, 1,
                0, 0, 0, 0, round(float(lat) * 1e7), round(float(lon) * 1e7), 4.0, RALLY))
        replies = self.send(MAV.MAVLink_mission_count_message(1, 1, len(items), RALLY))
        while replies and replies[-1].get_type() == "MISSION_REQUEST_INT":
            replies = self.send(items[replies[-1].seq])
        assert [r.get_type() for r in replies] == ["MISSION_ACK"]
        assert replies[0].type == MAV.MAV_MISSION_ACCEPTED

    def fly_to(self, x: float, y: float) -> None:
        """Arm, take off and hold over (x, y)."""
        assert self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
        nan = float("nan")  # NaN: PX4's "where the vehicle is", as MAVSDK sends it
        assert self.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan) == MAV.MAV_RESULT_ACCEPTED
        self.until(lambda: self.ap.mode_name == "AUTO.LOITER", 20.0, "takeoff")
        lat, lon, _ = SCN.origin.geodetic((x, y, 0.0))
        assert self.command(MAV.MAV_CMD_DO_REPOSITION, -1, 0, 0, nan, float(lat), float(lon),
                            nan) == MAV.MAV_RESULT_ACCEPTED
        self.until(lambda: np.hypot(*(self.sim.pos_enu[0, :2] - (x, y))) < 0.2
                   and np.linalg.norm(self.sim.vel_enu[0]) < 0.2, 30.0, "reposition")

    def returned(self) -> np.ndarray:
        """Command Return; where the vehicle lands (ENU, m)."""
        assert self.command(MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH) == MAV.MAV_RESULT_ACCEPTED
        self.until(lambda: not self.ap.armed, 60.0, "return and land")
        return self.sim.pos_enu[0].copy()


@pytest.mark.parametrize(("rally", "where"), [
    ([], "home"),
    ([(8.0, -4.0), (-8.0, 8.0)], (8.0, -4.0)),  # the closer of the two
    ([(16.0, -2.0), (8.0, 3.0)], (8.0, 3.0)),  # the closest is outside the fence, the next is taken
    ([(16.0, -2.0)], "home"),  # the only rally point, closer than home, lies outside the fence
])
def test_return_lands_at_the_closest_safe_point(rally: list[tuple[float, float]], where: Any) -> None:
    f = Flight()
    home = f.sim.pos_enu[0, :2].copy()
    if rally:
        f.upload_rally(rally)
    f.fly_to(12.0, -2.0)
    landed = f.returned()
    expect = home if where == "home" else np.array(where)
    assert np.hypot(*(landed[:2] - expect)) < 0.3, (landed, expect)
    assert landed[2] < 0.1
    assert not f.sim.pop_contacts()
