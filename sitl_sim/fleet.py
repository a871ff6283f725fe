"""The autopilots flying the vehicles of one ``LockstepSim``, stepped as ``sitl-sim`` steps them.

``AutopilotFleet.tick()`` ticks every vehicle's ``Autopilot`` at the simulated time on the
vehicle's true state and hands the simulation what the outputs change (arm state, rotor
effectiveness); ``apply_setpoints`` gives it their setpoints; ``AutopilotFleet.step(dt)`` does
all of that and advances the physics. Pure: no sockets, no clocks. The node
(``sitl_sim.node.SitlNode``) sends the outputs' messages on the vehicles' links; tests and
benches fly autopilots in process with the same code.

Frames and units: ENU world / FLU body, SI (``sitl_sim.autopilot``, docs/architecture.md,
"sitl-sim").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sitl_sim.autopilot import Autopilot, SimAttitude, SimSetpoint, TickOutput, VehicleSnapshot
from sitl_sim.lockstep import LockstepSim

__all__ = ["AutopilotFleet", "apply_setpoints"]

_HEALTHY = (1.0, 1.0, 1.0, 1.0)


class AutopilotFleet:
    """``autopilots[k]`` flying row k of ``sim`` (see the module docstring)."""

    def __init__(self, sim: LockstepSim, autopilots: Sequence[Autopilot]) -> None:
        if len(autopilots) != sim.n:
            raise ValueError(f"{len(autopilots)} autopilots for {sim.n} simulated vehicles")
        self.sim = sim
        self.autopilots = list(autopilots)
        self._armed = [False] * sim.n
        self._rotor_eff = [_HEALTHY] * sim.n

    def tick(self) -> list[TickOutput]:
        """Every autopilot's output at ``sim.t`` (row order); arm state and rotors handed to ``sim``."""
        sim = self.sim
        t = sim.t
        # One read of the state per tick: each LockstepSim property builds a fresh view.
        p_all, v_all, r_all, w_all = sim.pos_enu, sim.vel_enu, sim.R_enu_flu, sim.omega_flu
        a_all = sim.acc_enu
        landed = sim.landed.tolist()
        outs = []
        for k, ap in enumerate(self.autopilots):
            out = ap.tick(t, VehicleSnapshot(p_all[k], v_all[k], r_all[k], w_all[k], landed[k], a_all[k]))
            if out.armed != self._armed[k]:
                sim.set_armed(k, out.armed)
                self._armed[k] = out.armed
            if out.rotor_effectiveness != self._rotor_eff[k]:
                sim.set_rotor_effectiveness(k, out.rotor_effectiveness)
                self._rotor_eff[k] = out.rotor_effectiveness
            outs.append(out)
        return outs

    def step(self, dt: float) -> list[TickOutput]:
        """``tick()``, the setpoints handed over, the physics advanced by ``dt`` s; the outputs.

        Raises ``ValueError`` as ``apply_setpoints`` does (before the physics moves).
        """
        outs = self.tick()
        apply_setpoints(self.sim, [o.setpoint for o in outs])
        self.sim.step(dt)
        return outs


def apply_setpoints(sim: LockstepSim, setpoints: Sequence[SimSetpoint]) -> None:
    """Hand the autopilots' setpoints of one tick (one per vehicle, in row order) to ``sim``.

    Every row gets its position-path setpoint (``set_setpoints``, without jerk or snap:
    MAVLink setpoints carry none and PX4 feeds none forward); those with an ``attitude``
    then fly it on the attitude loop alone (``set_attitude_setpoints``), its thrust in
    weights turned into newtons by the airframe's weight. Raises ``ValueError`` as those do.
    """
    n = len(setpoints)
    pos = np.empty((n, 3))
    vel = np.empty((n, 3))
    acc = np.empty((n, 3))
    yaw = np.empty(n)
    rate = np.empty(n)
    att: list[tuple[int, SimAttitude]] = []
    for k, sp in enumerate(setpoints):
        pos[k], vel[k], acc[k] = sp.pos_enu, sp.vel_enu, sp.acc_enu
        yaw[k], rate[k] = sp.yaw_enu, sp.yaw_rate_enu
        if sp.attitude is not None:
            att.append((k, sp.attitude))
    sim.set_setpoints(pos, vel, acc, yaw, rate)
    if att:
        weight = sim.cfg.airframe.weight_n
        no_q = (math.nan, math.nan, math.nan, math.nan)
        sim.set_attitude_setpoints([no_q if a.q_enu_flu is None else a.q_enu_flu for _, a in att],
                                   [a.rates_flu for _, a in att], [a.thrust_weights * weight for _, a in att],
                                   idx=[k for k, _ in att])
