"""How well the SITL autopilot flies its orbit, Follow-Me and POSCTL: lockstep flights, measured.

Run: ``.venv/bin/python bench/bench_modes.py`` (a few seconds). Each flight is one
``sitl_sim.autopilot.Autopilot`` flying one ``LockstepSim`` vehicle of the paper world at
the node's 100 Hz, fed pymavlink message objects as a ground station would send them:
deterministic, the same numbers on every machine. The same flows over real UDP with MAVSDK
print their own figures (``pytest -s tests/test_sitl_modes.py``).

- Orbit (DO_ORBIT about (0, 0) at 9 m, above the boxes, front to the centre): from 6 s
  after the command, for 12 s, the radius error (mean and max of |d - r|, d the
  horizontal distance to the centre), the mean horizontal speed against the commanded
  one, the largest altitude error and the largest heading error (the yaw slews at
  ``MPC_YAWRAUTO_MAX``, 45 deg/s: a faster turn leaves the heading behind).
- Follow-Me: the scenario's moving target (``sitl_sim.target.TargetPath``) fed as
  FOLLOW_TARGET at 10 Hz (and at 1 Hz, MAVSDK's repeat of the last location), the vehicle
  at ``FLW_TGT_HT`` 8 m; from 8 s after the mode was entered, for 30 s: the horizontal
  distance kept (mean, max, min) against ``FLW_TGT_DST`` and the mean error of the angle
  from the target's course against ``FLW_TGT_FA``.
- POSCTL: the speed reached under a half forward stick (and what the stick shaping asks
  for), the distance to stop once the sticks centre, the drift over the next second.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from protocol.frames import enu_to_ned
from protocol.mavlink import mavlink
from protocol.world import load_scenario
from sitl_sim.autopilot import Autopilot, AutopilotConfig
from sitl_sim.autopilot.manual import stick_velocity_xy
from sitl_sim.fleet import AutopilotFleet
from sitl_sim.lockstep import LockstepSim, SimConfig
from sitl_sim.target import TargetPath

MAV = mavlink
SCN = load_scenario("paper")
GCS = MAV.MAVLink(None, srcSystem=255, srcComponent=190)
DT = 0.01


def lla(x: float, y: float, z: float) -> tuple[float, float, float]:
    return SCN.origin.geodetic((x, y, z))


class Flight:
    def __init__(self, spawn: int = 0) -> None:
        home = SCN.spawns[spawn]
        self.sim = LockstepSim(SimConfig(n_vehicles=1, scenario=SCN, spawns_enu=[home]))
        self.ap = Autopilot(AutopilotConfig.from_scenario(SCN, 1, home))
        self.fleet = AutopilotFleet(self.sim, [self.ap])
        self.track: list[tuple[float, np.ndarray, np.ndarray, float]] = []

    def send(self, msg: Any) -> list[Any]:
        msg.pack(GCS)
        return self.ap.handle(msg, self.sim.t)

    def command(self, cmd: int, *params: float) -> int:
        p = [float(x) for x in params] + [math.nan] * (7 - len(params))
        return self.send(MAV.MAVLink_command_long_message(1, 1, cmd, 0, *p))[0].result

    def run(self, seconds: float, each: Callable[[Flight], None] | None = None) -> None:
        s = self.sim
        for _ in range(round(seconds / DT)):
            if each is not None:
                each(self)
            self.fleet.step(DT)
            self.track.append((s.t, s.pos_enu[0].copy(), s.vel_enu[0].copy(), float(s.yaw_enu[0])))

    def take_off(self) -> None:
        self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.command(MAV.MAV_CMD_NAV_TAKEOFF)
        self.run(6.0)

    def window(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rows = [r for r in self.track if t0 <= r[0] < t1]
        return tuple(np.array([r[k] for r in rows]) for k in range(4))  # type: ignore[return-value]


def orbit(radius: float, speed: float) -> str:
    f = Flight()
    f.take_off()
    c = (0.0, 0.0, 9.0)
    assert f.command(MAV.MAV_CMD_DO_ORBIT, radius, speed, 0, math.nan, *lla(*c)) == MAV.MAV_RESULT_ACCEPTED
    t0 = f.sim.t
    f.run(18.0)
    _, p, v, yaw = f.window(t0 + 6.0, t0 + 18.0)
    err = np.abs(np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) - abs(radius))
    sp = np.hypot(v[:, 0], v[:, 1]).mean()
    to_c = np.arctan2(c[1] - p[:, 1], c[0] - p[:, 0])
    heading = np.degrees(np.abs(np.angle(np.exp(1j * (yaw - to_c))))).max()
    dz = np.abs(p[:, 2] - c[2]).max()
    return (f"| {radius:g} | {speed:g} | {math.degrees(speed / abs(radius)):.0f} | {err.mean():.3f} | "
            f"{err.max():.3f} | {sp:.3f} | {100 * (sp / speed - 1):+.1f} % | {dz:.3f} | {heading:.1f} |")


def follow(angle: float, distance: float, hz: float) -> str:
    path = TargetPath(SCN.target)
    f = Flight(spawn=1)
    f.take_off()
    f.ap.params.set("FLW_TGT_DST", distance)
    f.ap.params.set("FLW_TGT_FA", angle)
    main, sub = 4, 8
    assert f.command(MAV.MAV_CMD_DO_SET_MODE, 1, main, sub) == MAV.MAV_RESULT_ACCEPTED
    t0 = f.sim.t
    due = [t0]

    def feed(fl: Flight) -> None:
        if fl.sim.t < due[0]:
            return
        due[0] += 1.0 / hz
        pos, vel = path.state(fl.sim.t - t0)
        lat, lon, alt = lla(*pos)
        vn = [float(x) for x in enu_to_ned(vel)]
        fl.send(MAV.MAVLink_follow_target_message(0, 1, round(lat * 1e7), round(lon * 1e7), alt, vn,
                                                  [math.nan] * 3, [1.0, math.nan, math.nan, math.nan],
                                                  [math.nan] * 3, [math.nan] * 3, 0))

    f.run(38.0, feed)
    t, p, _, _ = f.window(t0 + 8.0, t0 + 38.0)
    tp = np.array([path.state(ti - t0)[0] for ti in t])
    tv = np.array([path.state(ti - t0)[1] for ti in t])
    d = np.hypot(p[:, 0] - tp[:, 0], p[:, 1] - tp[:, 1])
    bearing = np.arctan2(p[:, 1] - tp[:, 1], p[:, 0] - tp[:, 0])
    want = np.arctan2(tv[:, 1], tv[:, 0]) - math.radians(angle)
    off = np.degrees(np.abs(np.angle(np.exp(1j * (bearing - want)))))
    return (f"| {angle:g} | {distance:g} | {hz:g} | {d.mean():.3f} | {d.max():.3f} | {d.min():.3f} | "
            f"{off.mean():.1f} |")


def posctl() -> str:
    f = Flight()
    f.take_off()

    def sticks(x: int) -> Callable[[Flight], None]:
        return lambda fl: fl.send(MAV.MAVLink_manual_control_message(1, x, 0, 500, 0, 0))

    f.run(0.2, sticks(0))
    assert f.command(MAV.MAV_CMD_DO_SET_MODE, 1, 3, 0) == MAV.MAV_RESULT_ACCEPTED
    f.run(3.0, sticks(500))
    speed = float(np.hypot(*f.sim.vel_enu[0][:2]))
    at = f.sim.pos_enu[0].copy()
    f.run(3.0, sticks(0))
    stopped = f.sim.pos_enu[0].copy()
    f.run(1.0, sticks(0))
    want = float(np.hypot(*stick_velocity_xy(0.5, 0.0, 0.0, f.ap.params["MPC_VEL_MANUAL"],
                                             f.ap.params["MPC_XY_MAN_EXPO"], f.ap.params["MPC_HOLD_DZ"])))
    return (f"| {speed:.3f} | {want:.3f} | {np.linalg.norm((stopped - at)[:2]):.3f} | "
            f"{np.linalg.norm(f.sim.pos_enu[0] - stopped):.4f} |")


def main() -> None:
    print("Orbit about (0, 0) at 9 m, yaw to the centre (positive radius: clockwise)\n")
    print("| radius m | speed m/s | turn deg/s | radius error mean m | max m | speed flown m/s | "
          "vs commanded | altitude error max m | heading off the centre max deg |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r, v in ((1.0, 0.7), (1.0, 1.0), (1.8, 1.3), (2.5, 1.5), (-2.5, 2.0), (5.0, 3.0)):
        print(orbit(r, v))
    print("\nFollow-Me of the scenario target (FLW_TGT_HT 8 m above home)\n")
    print("| FLW_TGT_FA deg | FLW_TGT_DST m | FOLLOW_TARGET Hz | distance kept mean m | max m | min m | "
          "angle error mean deg |")
    print("|---|---|---|---|---|---|---|")
    for angle, distance, hz in ((180.0, 3.0, 10.0), (180.0, 3.0, 1.0), (180.0, 5.0, 10.0), (-90.0, 2.0, 10.0),
                                (0.0, 3.0, 10.0), (90.0, 2.0, 10.0), (90.0, 4.0, 10.0)):
        print(follow(angle, distance, hz))
    print("\nPOSCTL, half forward stick (x = 500) for 3 s, then centred\n")
    print("| speed reached m/s | stick shaping asks m/s | stopping distance m | drift in the next 1 s m |")
    print("|---|---|---|---|")
    print(posctl())


if __name__ == "__main__":
    main()
