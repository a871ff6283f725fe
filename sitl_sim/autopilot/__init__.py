"""A PX4-like autopilot for one simulated vehicle: modes, commands, parameters, offboard, telemetry.

Pure: ``Autopilot.handle(msg, now_s)`` turns one received MAVLink message into
the replies for the link it came on; ``Autopilot.tick(now_s, state)`` advances
the state machine and returns the telemetry due for every link, the commanded
arm state and the setpoint for ``LockstepSim``. No sockets, no clocks: ``now_s``
is the vehicle's time since boot (s), which is also what ``time_boot_ms`` on the
wire reports, and the vehicle's Unix clock is that plus the offset its owner sets
(``set_unix_offset``; SYSTEM_TIME reports both, TIMESYNC answers with the first).

``Autopilot`` is the composition of these parts, one module each, over the
state they share (``base``):

- ``modes``: the mode state machine (PX4 modes, arming, takeoff / land / hold /
  RTL / offboard transitions, failsafes, auto-disarm) and the setpoint each
  mode flies;
- ``commands``: the inbound side (COMMAND_LONG / COMMAND_INT dispatch and each
  command, the parameter protocol, message-interval requests, TIMESYNC);
- ``offboard``: the offboard setpoints of every form PX4 flies (position,
  velocity, acceleration in LOCAL_NED, BODY_NED and GLOBAL_INT; attitude or body
  rates with a thrust), checked, kept and flown in OFFBOARD;
- ``services``: MAVFTP and the log protocol of a vehicle with no files and no
  logs (NAKs, an empty log list), answered at once as PX4 answers them;
- ``telemetry``: which messages are streamed at which rates (HEARTBEAT,
  SYS_STATUS, EXTENDED_SYS_STATE, LOCAL_POSITION_NED, ATTITUDE_QUATERNION,
  SYSTEM_TIME, ...) and the messages sent on request;
- ``auto_mission``: AUTO.MISSION, the mission commands, MISSION_CURRENT and
  MISSION_ITEM_REACHED, and the uploaded geofence, over the mission protocol's
  state machine (``mission``). ``handle`` takes the link a message came on
  (any token); ``pop_directed`` gives the messages meant for one link only
  (a transfer's retries), with that token;
- ``orbit``: DO_ORBIT and PX4's orbit mode (POSCTL sub mode 1), ORBIT_EXECUTION_STATUS;
- ``follow_me``: FOLLOW_TARGET and AUTO.FOLLOW_TARGET (MAVSDK's follow_me);
- ``manual``: MANUAL_CONTROL sticks, POSCTL and ALTCTL, the manual-control-loss failsafe;
- ``home``: DO_SET_HOME;
- ``failures``: MAV_CMD_INJECT_FAILURE (motors, GPS, battery, MAVLink links) and
  PX4's reactions (failure detector, flight termination, battery, position-loss and
  ground-station-loss failsafes); the broken rotors reach ``LockstepSim`` through
  ``TickOutput.rotor_effectiveness``, the broken links the node through ``link_loss``.

Every public name is importable from here (``from sitl_sim.autopilot import X``).

Notes
-----
The MAVLink contract is PX4's, as MAVSDK, MAVProxy and pymavlink scripts rely on
it; each module's docstring lists the part it implements. Frames: inside ENU
world / FLU body (``pos_enu``, ``R_enu_flu``); every NED/FRD quantity on the
wire goes through ``protocol.frames`` / ``protocol.mavlink``.
"""

from __future__ import annotations

from sitl_sim.autopilot.auto_mission import MISSION, MISSION_PARAM_SPECS, MissionFlight, UploadedFence
from sitl_sim.autopilot.base import (
    AutopilotConfig,
    LogLine,
    SimAttitude,
    SimSetpoint,
    TickOutput,
    VehicleSnapshot,
)
from sitl_sim.autopilot.commands import FORCE_MAGIC, CommandHandlers
from sitl_sim.autopilot.failures import FAILURE_PARAM_SPECS, LINK_COUNT, FailureInjection, passes_link_failure
from sitl_sim.autopilot.follow_me import FOLLOW_PARAM_SPECS, FOLLOW_TARGET, FollowTargetFlight
from sitl_sim.autopilot.home import HomeCommands
from sitl_sim.autopilot.manual import ALTCTL, MANUAL_PARAM_SPECS, POSCTL, ManualFlight
from sitl_sim.autopilot.mission import MissionProtocol
from sitl_sim.autopilot.modes import ModeMachine
from sitl_sim.autopilot.offboard import OffboardControl
from sitl_sim.autopilot.orbit import ORBIT, ORBIT_PARAM_SPECS, OrbitFlight
from sitl_sim.autopilot.services import ServiceHandlers
from sitl_sim.autopilot.telemetry import STREAM_DEFAULT_HZ, TelemetryBuilder
from sitl_sim.params import ParamSet, default_specs

__all__ = [
    "ALTCTL",
    "FAILURE_PARAM_SPECS",
    "FOLLOW_PARAM_SPECS",
    "FOLLOW_TARGET",
    "FORCE_MAGIC",
    "LINK_COUNT",
    "MANUAL_PARAM_SPECS",
    "MISSION",
    "MISSION_PARAM_SPECS",
    "MODE_PARAM_SPECS",
    "ORBIT",
    "ORBIT_PARAM_SPECS",
    "POSCTL",
    "STREAM_DEFAULT_HZ",
    "Autopilot",
    "AutopilotConfig",
    "LogLine",
    "MissionProtocol",
    "SimAttitude",
    "SimSetpoint",
    "TickOutput",
    "UploadedFence",
    "VehicleSnapshot",
    "passes_link_failure",
]


MODE_PARAM_SPECS = MISSION_PARAM_SPECS + ORBIT_PARAM_SPECS + FOLLOW_PARAM_SPECS + MANUAL_PARAM_SPECS
"""The parameters of the modes beyond the mode machine's (missions, orbit, Follow-Me, sticks)."""


class Autopilot(FailureInjection, OrbitFlight, FollowTargetFlight, ManualFlight, HomeCommands, MissionFlight,
                OffboardControl, ModeMachine, CommandHandlers, ServiceHandlers, TelemetryBuilder):
    """PX4-like autopilot of one vehicle (see the module docstring).

    One object: the failures, the modes, the mission flight, the offboard control,
    the mode machine, the command handlers and the telemetry builder are mixins over
    one shared state, so the per-tick path calls each part's methods directly.
    Without ``params`` the vehicle has the default parameters and those of the modes
    and failures (``MODE_PARAM_SPECS``, ``FAILURE_PARAM_SPECS``).
    """

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        if params is None:
            params = ParamSet(default_specs(config.sysid, config.takeoff_alt_m) + MODE_PARAM_SPECS
                              + FAILURE_PARAM_SPECS)
        super().__init__(config, params)
        self._last_tick: float | None = None

    def tick(self, now_s: float, state: VehicleSnapshot) -> TickOutput:
        """Advance modes, timers and failsafes to ``now_s``; telemetry, arm state and setpoint."""
        dt = 0.0 if self._last_tick is None else max(0.0, now_s - self._last_tick)
        self._last_tick = now_s
        self._now = now_s
        self._state = state
        self._update_ground(state, now_s)
        self._check_failsafe(now_s, state)
        self._failure_tick(now_s, state)
        self._auto_disarm(now_s)
        self._mission_tick(now_s, state)
        sp = self._guidance(state, dt)
        msgs, self._outbox = self._outbox, []
        msgs.extend(self._telemetry(now_s, state))
        return TickOutput(msgs, self.motors_on, sp, self.rotor_effectiveness)
