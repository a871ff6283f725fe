"""SITL benchmarks: lockstep real-time factor, rotorpy comparison, CPU per networked vehicle.

Run from the repository root::

    .venv/bin/python bench/bench_sitl.py            # radswarm only (rotorpy column skipped)
    .venv-bench/bin/python bench/bench_sitl.py      # with rotorpy installed: adds the comparison

Prints three markdown tables:

1. Lockstep real-time factor (simulated s per wall s) for N = 1, 3, 10, 100 vehicles
   hovering and circling (500 Hz RK4 physics, 250 Hz geometric controller, detectors,
   target, contact checks, setpoints renewed at 100 Hz as the ground station does).
2. One vehicle on the same hover and 2 m/s figure-eight, radswarm's LockstepSim against
   rotorpy's Multirotor + SE3Control with the same Firefly mass/inertia/rotor limits,
   stepped at the same 500 Hz, in the same run: wall time, the ratio, and tracking RMS.
3. CPU per networked vehicle: ``sitl-sim --vehicles N`` running in real time (MAVLink
   endpoints up, Zenoh off), CPU seconds per wall second per vehicle from /proc.

Wall-clock timings include whatever else the machine is doing; table 1 gives the best of
three runs and also the rate per CPU second of this process, which sharing the machine
disturbs less. Each table-1 case starts with a short untimed run, so that loading (or, on
a clean checkout, compiling) the numba kernels is not in the numbers. The
ratios in table 2 come from the same run and are the numbers to compare.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from protocol.world import load_scenario
from sitl_sim.airframe import load_airframe
from sitl_sim.controller import GeometricController, Reference
from sitl_sim.lockstep import LockstepSim, SimConfig

try:
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.vehicles.crazyflie_params import quad_params as _cf_params
    from rotorpy.vehicles.multirotor import Multirotor
    ROTORPY = True
except ImportError:
    ROTORPY = False

FIREFLY = load_airframe()
PAPER = load_scenario("paper")


# ----------------------------------------------------------------------------- references


def figure_eight(t: float, v_max: float = 2.0, centre=(0.0, -2.0, 2.0)) -> dict[str, np.ndarray | float]:
    """Gerono lemniscate with peak speed v_max, derivatives up to snap (as tests/test_sitl_controller.py)."""
    A, B = 2.5, 1.5
    w = v_max / math.hypot(A, B)

    def d(amp: float, k: float, n: int) -> float:
        return amp * k**n * math.sin(k * t + n * math.pi / 2)

    out = {}
    for n, key in enumerate(("pos", "vel", "acc", "jerk", "snap")):
        v = np.array([d(A, w, n), d(B / 2, 2 * w, n), 0.0])
        out[key] = v + np.asarray(centre) if n == 0 else v
    out["yaw"] = 0.0
    return out


def hover(t: float, centre=(0.0, -2.0, 2.0)) -> dict[str, np.ndarray | float]:
    z = np.zeros(3)
    return {"pos": np.asarray(centre, float), "vel": z, "acc": z, "jerk": z, "snap": z, "yaw": 0.0}


# ----------------------------------------------------------------------------- radswarm


def lockstep_rtf(n: int, sim_s: float, repeat: int = 3) -> tuple[float, float]:
    """(simulated s per wall s, simulated s per CPU s of this process) for N vehicles, best of ``repeat``."""
    runs = [_lockstep_run(n, sim_s) for _ in range(repeat)]
    return max(r[0] for r in runs), max(r[1] for r in runs)


def _lockstep_run(n: int, sim_s: float) -> tuple[float, float]:
    sim = LockstepSim(SimConfig(n_vehicles=n, scenario=PAPER))
    sim.set_armed(None, True)
    home = sim.spawns_enu + np.array([0.0, 0.0, 2.0])
    sim.reset_state(None, home)
    phase = np.arange(n) * 0.7
    dt_sp = 0.01
    # The setpoint stream is made before the clock starts: the table times the simulation.
    # Small circles (r = 0.3 m, 0.6 m/s) keep every vehicle moving and clear of the others.
    t = np.arange(round(sim_s / dt_sp))[:, None] * dt_sp
    c, s = np.cos(2 * t + phase), np.sin(2 * t + phase)
    z = np.zeros_like(c)
    pos = home + 0.3 * np.stack([c, s, z], axis=-1)
    vel = 0.6 * np.stack([-s, c, z], axis=-1)
    acc = -1.2 * np.stack([c, s, z], axis=-1)
    yaw = np.zeros(n)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(len(t)):
        sim.set_setpoints(pos[k], vel[k], acc[k], yaw)
        sim.step(dt_sp)
    return sim_s / (time.perf_counter() - t0), sim_s / (time.process_time() - c0)


def radswarm_track(traj, sim_s: float) -> tuple[float, float]:
    """Wall seconds and RMS error (m) of one vehicle on ``traj``, started on it."""
    sim = LockstepSim(SimConfig(n_vehicles=1, scenario=PAPER, spawns_enu=((0.0, -2.0, 0.0),)))
    sim.set_armed(0, True)
    r = traj(0.0)
    ref = Reference(pos_enu=r["pos"][None], vel_enu=r["vel"][None], acc_enu=r["acc"][None],
                    jerk_enu=r["jerk"][None], snap_enu=r["snap"][None], yaw_enu=np.zeros(1),
                    yaw_rate=np.zeros(1), yaw_acc=np.zeros(1))
    start = GeometricController(FIREFLY)(r["pos"][None], r["vel"][None], r["acc"][None], np.eye(3)[None],
                                         np.zeros((1, 3)), ref)
    sim.reset_state(0, r["pos"], r["vel"], start.R_d, start.omega_d)
    dt = 1.0 / sim.cfg.control_hz
    err = []
    t0 = time.perf_counter()
    for k in range(round(sim_s / dt)):
        r = traj(k * dt)
        sim.set_setpoints(r["pos"][None], r["vel"][None], r["acc"][None], [r["yaw"]],
                          jerk_enu=r["jerk"][None], snap_enu=r["snap"][None])
        err.append(float(np.linalg.norm(sim.pos_enu[0] - r["pos"])))
        sim.step(dt)
    return time.perf_counter() - t0, float(np.sqrt(np.mean(np.square(err))))


# ----------------------------------------------------------------------------- rotorpy


def _rotorpy_firefly() -> dict:
    p = dict(_cf_params)
    d = FIREFLY.arm_length_m / math.sqrt(2)
    speed_max = 838.0   # rad/s, RotorS Firefly
    k_eta = FIREFLY.rotor_thrust_max_n / speed_max**2
    p.update({
        "mass": FIREFLY.mass_kg, "Ixx": FIREFLY.inertia_kg_m2[0], "Iyy": FIREFLY.inertia_kg_m2[1],
        "Izz": FIREFLY.inertia_kg_m2[2], "Ixy": 0.0, "Iyz": 0.0, "Ixz": 0.0,
        "rotor_pos": {"r1": np.array([d, d, 0.0]), "r2": np.array([d, -d, 0.0]),
                      "r3": np.array([-d, -d, 0.0]), "r4": np.array([-d, d, 0.0])},
        "k_eta": k_eta, "k_m": FIREFLY.moment_coeff_m * k_eta, "tau_m": FIREFLY.motor_tau_s,
        "rotor_speed_min": 0.0, "rotor_speed_max": speed_max, "motor_noise_std": 0.0,
    })
    return p


def rotorpy_track(traj, sim_s: float, dt: float) -> tuple[float, float]:
    params = _rotorpy_firefly()
    r = traj(0.0)
    w_hover = math.sqrt(FIREFLY.weight_n / 4 / params["k_eta"])
    state = {"x": r["pos"].copy(), "v": r["vel"].copy(), "q": np.array([0.0, 0.0, 0.0, 1.0]),
             "w": np.zeros(3), "wind": np.zeros(3), "rotor_speeds": np.full(4, w_hover)}
    vehicle = Multirotor(params, initial_state=state, aero=False)
    ctl = SE3Control(params)
    err = []
    t0 = time.perf_counter()
    for k in range(round(sim_s / dt)):
        r = traj(k * dt)
        flat = {"x": r["pos"], "x_dot": r["vel"], "x_ddot": r["acc"], "x_dddot": r["jerk"],
                "x_ddddot": r["snap"], "yaw": r["yaw"], "yaw_dot": 0.0}
        err.append(float(np.linalg.norm(state["x"] - r["pos"])))
        state = vehicle.step(state, ctl.update(k * dt, state, flat), dt)
    return time.perf_counter() - t0, float(np.sqrt(np.mean(np.square(err))))


# ----------------------------------------------------------------------------- networked CPU


def _free_udp_ports(k: int) -> list[int]:
    socks = []
    try:
        for _ in range(k):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def networked_cpu(n: int, measure_s: float) -> float | None:
    exe = shutil.which("sitl-sim", path=str(Path(sys.executable).parent)) or shutil.which("sitl-sim")
    if exe is None or not Path("/proc/self/stat").exists():
        return None
    base, gcs = _free_udp_ports(2)
    proc = subprocess.Popen([exe, "--vehicles", str(n), "--base-port", str(base), "--gcs-port", str(gcs),
                             "--zenoh", "none"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(2.0)   # start-up (imports, first setpoints) is not what is measured
        if proc.poll() is not None:
            return None
        c0, w0 = _cpu_s(proc.pid), time.monotonic()
        time.sleep(measure_s)
        c1, w1 = _cpu_s(proc.pid), time.monotonic()
        return (c1 - c0) / (w1 - w0) / n
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ----------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sim-s", type=float, default=4.0, help="simulated seconds per lockstep case")
    ap.add_argument("--track-s", type=float, default=4.0, help="simulated seconds per tracking case")
    ap.add_argument("--cpu-s", type=float, default=4.0, help="wall seconds per networked case")
    ap.add_argument("--no-net", action="store_true", help="skip the networked CPU table")
    args = ap.parse_args()

    print("## Lockstep real-time factor (500 Hz RK4 physics, 250 Hz controller)\n")
    print("| N | real-time factor (wall) | per CPU second | vehicle-s per wall s | CPU µs per physics step |")
    print("|---|---|---|---|---|")
    _lockstep_run(1, 0.2)
    for n in (1, 3, 10, 100):
        rtf, rtf_cpu = lockstep_rtf(n, args.sim_s)
        print(f"| {n} | {rtf:.1f}x | {rtf_cpu:.1f}x | {rtf * n:.0f} | {1e6 / (500.0 * rtf_cpu):.0f} |",
              flush=True)

    print("\n## One vehicle, radswarm LockstepSim vs rotorpy Multirotor + SE3Control (500 Hz)\n")
    if not ROTORPY:
        print("rotorpy is not importable in this interpreter: rotorpy columns skipped "
              "(create .venv-bench as bench/bench_sitl.py's docstring says).\n")
    print("| case | radswarm wall s | radswarm RMS m | rotorpy wall s | rotorpy RMS m "
          "| rotorpy / radswarm time |")
    print("|---|---|---|---|---|---|")
    for name, traj in (("hover", hover), ("figure-eight 2 m/s", figure_eight)):
        w_r, e_r = radswarm_track(traj, args.track_s)
        if ROTORPY:
            w_p, e_p = rotorpy_track(traj, args.track_s, 1.0 / 500.0)
            print(f"| {name} | {w_r:.2f} | {e_r:.4f} | {w_p:.2f} | {e_p:.4f} | {w_p / w_r:.2f} |", flush=True)
        else:
            print(f"| {name} | {w_r:.2f} | {e_r:.4f} | - | - | - |", flush=True)

    if args.no_net:
        return
    print("\n## CPU per networked vehicle (sitl-sim in real time, Zenoh off)\n")
    print("| N | CPU per vehicle (% of one core) |")
    print("|---|---|")
    for n in (1, 3, 10):
        cpu = networked_cpu(n, args.cpu_s)
        print(f"| {n} | {'-' if cpu is None else f'{100 * cpu:.1f} %'} |", flush=True)


if __name__ == "__main__":
    main()
