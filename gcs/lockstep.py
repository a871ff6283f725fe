"""Lockstep runs: the ground station and the simulator in one process on one simulated clock.

No sockets and no wall clock: ``sitl_sim.lockstep.LockstepSim`` stands in for
the vehicles and the network, and ``gcs.core.station.GroundStation`` -- the very
loop body ``gcs serve`` runs -- flies them. Deterministic for a seed and many
times faster than real time, for Monte-Carlo studies, the scale benchmarks and
fast end-to-end tests. This is the one ``gcs`` module that imports ``sitl_sim``.

Bring-up is the autopilot's take-off done directly: arm, climb to
``takeoff_alt_m`` above the spawn point, then join the team.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs.config import DeploymentConfig
from gcs.core.station import GroundStation, StationStep
from sitl_sim.detectors import DetectorModel
from sitl_sim.lockstep import LockstepSim, SimConfig

__all__ = ["LockstepResult", "run_lockstep"]


@dataclass(frozen=True)
class LockstepResult:
    """A lockstep run: decision, safety minima while airborne, and the recorded series."""

    decision: str | None
    decided_at_s: float | None
    pfa_bound: float
    pmd_bound: float
    formation_pmd_bound: float | None
    min_inter_vehicle_m: float
    """Closest pair of airborne vehicles, m (take-off included)."""
    min_vehicle_target_m: float
    """Closest vehicle to the target once the team flies under the station, m (the take-off
    climb, where the autopilots fly and the target may pass a spawn, is left out)."""
    sim_time_s: float
    wall_time_s: float
    cycle_ms: NDArray[np.float64]
    contacts: int
    """Contact events (obstacle, geofence, hard touch-down); an obstacle contact's end is not one."""
    deepest_contact_m: float
    """Deepest penetration of any obstacle contact that ended, m (0 when none)."""
    t: NDArray[np.float64]
    pos_enu: NDArray[np.float64]
    target_enu: NDArray[np.float64]


def run_lockstep(cfg: DeploymentConfig, *, hot: bool = True, seed: int = 0, max_time_s: float = 120.0,
                 takeoff_alt_m: float = 2.5, stop_at_decision: bool = True,
                 max_ticks: int | None = None, station: GroundStation | None = None) -> LockstepResult:
    """Fly ``cfg``'s team in lockstep at ``cfg.rates.loop_hz`` until the decision (or ``max_time_s``).

    ``station`` replaces the ground station built from ``cfg.station`` (a benchmark passes one
    that times its steps, or that solves its formation on a worker).
    """
    n = len(cfg.vehicles)
    det = cfg.detection
    sim = LockstepSim(SimConfig(
        n_vehicles=n, scenario=cfg.scenario, seed=seed, first_sysid=cfg.vehicles[0].sysid,
        detector=DetectorModel(chi_m2=cfg.vehicles[0].cross_section_m2, beta_cps=det.beta_cps, a=det.a,
                               hot=hot)))
    sysids = [int(s) for s in sim.sysids]
    if sysids != cfg.sysids:
        raise ValueError(f"lockstep needs consecutive sysids from {sysids[0]}, config has {cfg.sysids}")
    station = GroundStation(cfg.station) if station is None else station
    dt = 1.0 / cfg.rates.loop_hz
    rng = np.random.default_rng(seed)
    sim.set_armed(None, True)
    climb = sim.pos_enu.copy()
    climb[:, 2] = takeoff_alt_m
    sim.set_setpoints(climb, np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n))
    active: list[int] = []
    ts, ps, tg, cycles = [], [], [], []
    min_ij = min_it = np.inf
    last: StationStep | None = None
    wall0 = time.perf_counter()
    ticks = 0
    while sim.t < max_time_s and (max_ticks is None or ticks < max_ticks):
        sim.step(dt)
        ticks += 1
        t = sim.t
        pos, vel = sim.pos_enu, sim.vel_enu
        station.observe_target(sim.target_track(rng))
        for k, s in enumerate(sysids):
            station.observe_vehicle(s, t, pos[k], vel[k])
        for b in sim.pop_count_batches():
            station.add_counts(b)
        if not active and np.all(np.abs(pos[:, 2] - takeoff_alt_m) < 0.1):
            active = list(sysids)
        c0 = time.perf_counter()
        last = station.step(t, dt, active, active)
        cycles.append((time.perf_counter() - c0) * 1e3)
        if last.setpoints:
            idx = [sysids.index(s) for s in last.setpoints]
            outs = list(last.setpoints.values())
            # As over MAVLink (sitl_sim.node): no jerk or snap feed-forward. Differenced from
            # the planner's acceleration steps they asked for more moment than the rotors have.
            zero = np.zeros((len(idx), 3))
            sim.set_setpoints(np.asarray([o.pos_enu for o in outs]), np.asarray([o.vel_enu for o in outs]),
                              np.asarray([o.acc_enu for o in outs]), np.asarray([o.yaw_enu for o in outs]),
                              idx=idx, jerk_enu=zero, snap_enu=zero)
        target_pos, _ = sim.target_state()
        airborne = pos[:, 2] > 0.1
        if airborne.sum() >= 2:
            p = pos[airborne]
            dij = np.linalg.norm(p[:, None] - p[None], axis=-1)
            min_ij = min(min_ij, float(dij[np.triu_indices(len(p), 1)].min()))
        if active and airborne.any():
            min_it = min(min_it, float(np.linalg.norm(pos[airborne] - target_pos, axis=-1).min()))
        ts.append(t)
        ps.append(pos.copy())
        tg.append(target_pos.copy())
        if stop_at_decision and last.detection.decision != "pending":
            break
    assert last is not None
    d = last.detection
    contacts = sim.pop_contacts()
    return LockstepResult(
        decision=None if d.decision == "pending" else d.decision, decided_at_s=d.decided_at_s,
        pfa_bound=d.pfa_bound, pmd_bound=d.pmd_bound,
        formation_pmd_bound=last.formation.pmd_bound if last.formation else None,
        min_inter_vehicle_m=min_ij, min_vehicle_target_m=min_it, sim_time_s=sim.t,
        wall_time_s=time.perf_counter() - wall0, cycle_ms=np.asarray(cycles),
        contacts=sum(c.kind != "obstacle_left" for c in contacts),
        deepest_contact_m=max((c.depth_m for c in contacts if c.kind == "obstacle_left"), default=0.0),
        t=np.asarray(ts), pos_enu=np.asarray(ps), target_enu=np.asarray(tg))
