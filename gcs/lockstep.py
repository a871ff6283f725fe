"""Lockstep runs: the ground station and the simulator in one process on one simulated clock.

No sockets and no wall clock: ``sitl_sim.lockstep.LockstepSim`` stands in for
the vehicles and the network, and ``gcs.core.station.GroundStation`` -- the very
loop body ``gcs serve`` runs -- flies them. Deterministic for a seed and many
times faster than real time, for Monte-Carlo studies, the scale benchmarks and
fast end-to-end tests. This is the one ``gcs`` module that imports ``sitl_sim``.

Bring-up is the autopilot's take-off done directly: arm, climb to
``takeoff_alt_m`` above the spawn point, then join the team.

Randomised scenarios (``gcs campaign``, ``gcs.campaign.draws``): ``spawn_offsets_enu`` moves
each vehicle's spawn point (``base_spawns`` gives the unmoved ones), ``target_t0_s`` starts the
target that far along its path (a later start pose, earlier phase changes) and
``target_shift_enu`` moves its whole path; ``track_noise_m`` replaces the scenario's Gaussian
noise on the track's position with its own sigma, drawn from ``track_noise_seed``.
``stop_at_deadline`` flies on after an early decision until the window's deadline, so the
recorded trajectory covers the whole window.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import msgspec
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs.config import DeploymentConfig
from gcs.core.station import GroundStation, StationStep
from protocol.topics import TargetTrack
from protocol.world import Scenario
from sitl_sim.detectors import DetectorModel
from sitl_sim.lockstep import LockstepSim, SimConfig, resolve_spawns

__all__ = ["LockstepResult", "base_spawns", "run_lockstep"]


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
    window_start_s: float | None = None
    """Simulated time the detection window opened (the team's first tick, or once the team was in
    formation: ``planner.window_opens``), s; None if it never did."""
    statistic: float = 0.0
    """The LRT statistic at the end (frozen at the decision)."""
    threshold: float | None = None
    """Its threshold J(p) at the end (frozen at the decision); None while the data gives none."""
    spawns_enu: NDArray[np.float64] | None = None
    """(N, 3) where the vehicles stood at the start, m ENU."""


def base_spawns(cfg: DeploymentConfig) -> NDArray[np.float64]:
    """(N, 3) spawn points, m ENU, of ``cfg``'s team in lockstep before any ``spawn_offsets_enu``."""
    skip = cfg.vehicles[0].sysid - 1
    return resolve_spawns(cfg.scenario, skip + len(cfg.vehicles))[skip:]


def _sim_scenario(cfg: DeploymentConfig, target_shift_enu: tuple[float, float]) -> Scenario:
    dx, dy = (float(v) for v in target_shift_enu)
    if not (math.isfinite(dx) and math.isfinite(dy)):
        raise ValueError(f"target_shift_enu = {target_shift_enu!r}: must be finite")
    if dx == 0.0 and dy == 0.0:
        return cfg.scenario
    spec = cfg.scenario.target
    moved = msgspec.structs.replace(
        spec, start=(spec.start[0] + dx, spec.start[1] + dy),
        waypoints=[(w[0], w[1] + dx, w[2] + dy) for w in spec.waypoints])
    return msgspec.structs.replace(cfg.scenario, target=moved)


def run_lockstep(cfg: DeploymentConfig, *, hot: bool = True, seed: int = 0, max_time_s: float = 120.0,
                 takeoff_alt_m: float = 2.5, stop_at_decision: bool = True,
                 max_ticks: int | None = None, station: GroundStation | None = None,
                 spawn_offsets_enu: ArrayLike | None = None, target_t0_s: float = 0.0,
                 target_shift_enu: tuple[float, float] = (0.0, 0.0), track_noise_m: float | None = None,
                 track_noise_seed: int | None = None, stop_at_deadline: bool = False) -> LockstepResult:
    """Fly ``cfg``'s team in lockstep at ``cfg.rates.loop_hz`` until the decision (or ``max_time_s``).

    ``station`` replaces the ground station built from ``cfg.station`` (a benchmark passes one
    that times its steps, or that solves its formation on a worker).

    The scenario's draws (module docstring): ``spawn_offsets_enu`` (N, 3) m added to
    ``base_spawns(cfg)`` (the moved points must stay in the workspace, out of obstacles and
    1.5 m apart: ``ValueError`` otherwise); ``target_t0_s`` s the target has travelled at the
    start; ``target_shift_enu`` (dx, dy) m moving its path (the simulated target only: the
    station learns the target from its track); ``track_noise_m`` the sigma (m) of the Gaussian
    noise on the track's x and y the station receives, None: the scenario's, from
    ``track_noise_seed`` (default ``seed``). With ``stop_at_deadline`` the run ends only once
    the window's deadline has passed and the test has decided (or at ``max_time_s``).
    """
    n = len(cfg.vehicles)
    det = cfg.detection
    spawns = None
    if spawn_offsets_enu is not None:
        off = np.asarray(spawn_offsets_enu, dtype=float)
        if off.shape != (n, 3) or not np.all(np.isfinite(off)):
            raise ValueError(f"spawn_offsets_enu: need {n} finite (dx, dy, dz) rows, got shape {off.shape}")
        spawns = tuple(tuple(map(float, p)) for p in base_spawns(cfg) + off)
    if track_noise_m is not None and not (math.isfinite(track_noise_m) and track_noise_m >= 0):
        raise ValueError(f"track_noise_m = {track_noise_m!r}: must be finite and >= 0")
    sim = LockstepSim(SimConfig(
        n_vehicles=n, scenario=_sim_scenario(cfg, target_shift_enu), seed=seed,
        first_sysid=cfg.vehicles[0].sysid, spawns_enu=spawns, target_t0_s=target_t0_s,
        detector=DetectorModel(chi_m2=cfg.vehicles[0].cross_section_m2, beta_cps=det.beta_cps, a=det.a,
                               hot=hot)))
    sysids = [int(s) for s in sim.sysids]
    if sysids != cfg.sysids:
        raise ValueError(f"lockstep needs consecutive sysids from {sysids[0]}, config has {cfg.sysids}")
    station = GroundStation(cfg.station) if station is None else station
    dt = 1.0 / cfg.rates.loop_hz
    rng = np.random.default_rng(seed)
    noise_rng = None if track_noise_m is None else np.random.default_rng(
        seed if track_noise_seed is None else track_noise_seed)
    vel_noise = cfg.scenario.target.noise_vel_m_s
    spawned = sim.pos_enu.copy()
    window_start: float | None = None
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
        if noise_rng is None:
            station.observe_target(sim.target_track(rng))
        else:
            station.observe_target(_noisy_track(sim, noise_rng, track_noise_m or 0.0, vel_noise))
        for k, s in enumerate(sysids):
            station.observe_vehicle(s, t, pos[k], vel[k])
        for b in sim.pop_count_batches():
            station.add_counts(b)
        if not active and np.all(np.abs(pos[:, 2] - takeoff_alt_m) < 0.1):
            active = list(sysids)
        c0 = time.perf_counter()
        last = station.step(t, dt, active, active)
        cycles.append((time.perf_counter() - c0) * 1e3)
        if window_start is None:
            # The station opens its window at the team's first tick or once it is in formation
            # (planner.window_opens).
            window_start = station.window_start_s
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
        if last.detection.decision != "pending" and (
                (stop_at_deadline and window_start is not None and t >= window_start + det.deadline_s)
                or (stop_at_decision and not stop_at_deadline)):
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
        t=np.asarray(ts), pos_enu=np.asarray(ps), target_enu=np.asarray(tg), window_start_s=window_start,
        statistic=d.statistic, threshold=d.threshold, spawns_enu=spawned)


def _noisy_track(sim: LockstepSim, rng: np.random.Generator, sigma_m: float, vel_sigma_m_s: float
                 ) -> TargetTrack:
    """The target track at ``sim.t``: Gaussian noise of ``sigma_m`` on x, y, the scenario's on velocity."""
    pos, vel = sim.target_state()
    if sigma_m > 0:
        pos[:2] += rng.normal(0.0, sigma_m, 2)
    if vel_sigma_m_s > 0:
        vel[:2] += rng.normal(0.0, vel_sigma_m_s, 2)
    return TargetTrack(t=sim.t, pos_enu=tuple(map(float, pos)), vel_enu=tuple(map(float, vel)))
