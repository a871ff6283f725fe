"""CPU per networked vehicle of ``sitl-sim``, as a table.

For each fleet size N the script starts ``sitl-sim --vehicles N`` on free ports,
listens where the vehicles send their offboard links, optionally streams offboard
setpoints to every vehicle at 50 Hz (as ``gcs serve`` does at 100 Hz per fleet),
and reads the process' CPU time from /proc over a measuring window. The baseline,
measured in the same run, is ``LockstepSim`` alone stepping the same N vehicles
in this process for the same simulated time; the ratio is what the autopilots,
telemetry and sockets cost on top of the physics.

    .venv/bin/python bench/bench_sitl_network.py [--window 8] [--sizes 1,3,10]

Linux only (reads /proc/<pid>/stat).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from benchlib import cpu_s, free_base

from protocol.mavlink import Setpoint, connect, mavlink, setpoint_to_msg
from protocol.world import load_scenario
from sitl_sim.lockstep import LockstepSim, SimConfig

SITL = str(Path(sys.executable).with_name("sitl-sim"))


def physics_cpu_per_sim_s(n: int, sim_s: float) -> float:
    """CPU seconds per simulated second of LockstepSim alone (hovering, 100 Hz setpoints)."""
    sim = LockstepSim(SimConfig(n, load_scenario("paper")))
    sim.set_armed(None, True)
    hover = np.add(sim.spawns_enu, (0.0, 0.0, 2.0))
    t0 = time.process_time()
    for _ in range(round(sim_s * 100)):
        sim.set_setpoints(hover)
        sim.step(0.01)
    return (time.process_time() - t0) / sim_s


def networked(n: int, window: float, stream: bool) -> tuple[float, int]:
    """(CPU seconds per wall second of sitl-sim with n vehicles, overruns)."""
    base, gcs = free_base(n), free_base(1)
    conns = [connect(f"udpin:127.0.0.1:{base + k}") for k in range(n)]
    gcs_conn = connect(f"udpin:127.0.0.1:{gcs}")
    proc = subprocess.Popen([SITL, "--vehicles", str(n), "--base-port", str(base), "--gcs-port", str(gcs),
                             "--zenoh", "none"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for k, c in enumerate(conns):
            if c.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is None:
                raise RuntimeError(f"no heartbeat from vehicle {k + 1}")
        spawns = LockstepSim(SimConfig(n, load_scenario("paper"))).spawns_enu
        sps = [setpoint_to_msg(Setpoint(pos_enu=tuple(spawns[k] + (0.0, 0.0, 2.0)), yaw_enu=0.0), k + 1)
               for k in range(n)]

        def pump(duration: float) -> None:
            end = time.monotonic() + duration
            nxt = time.monotonic()
            while (now := time.monotonic()) < end:
                for c in [*conns, gcs_conn]:
                    while c.recv_msg() is not None:
                        pass
                if stream and now >= nxt:
                    for c, sp in zip(conns, sps, strict=True):
                        c.mav.send(sp)
                    nxt += 0.02
                time.sleep(0.002)

        if stream:
            pump(0.5)
            for k, c in enumerate(conns):
                c.mav.command_long_send(k + 1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, *[math.nan] * 4)
                c.mav.command_long_send(k + 1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *[math.nan] * 6)
        pump(3.0)  # warm-up (and take-off when streaming)
        c0, t0 = cpu_s(proc.pid), time.monotonic()
        pump(window)
        c1, t1 = cpu_s(proc.pid), time.monotonic()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        for c in [*conns, gcs_conn]:
            c.close()
    m = re.search(r"(\d+) overruns", err or "")
    return (c1 - c0) / (t1 - t0), int(m.group(1)) if m else -1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=8.0, help="measuring window per row, s")
    ap.add_argument("--sizes", default="1,3,10", help="fleet sizes, comma separated")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"sitl-sim CPU, window {args.window:g} s, loop 100 Hz, physics 500 Hz; "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print()
    print("| N | mode | sitl-sim CPU % | CPU % per vehicle | physics-only CPU % | ratio | overruns |")
    print("|---|---|---|---|---|---|---|")
    for n in sizes:
        phys = physics_cpu_per_sim_s(n, 4.0)
        for stream in (False, True):
            cpu, over = networked(n, args.window, stream)
            mode = "offboard 50 Hz" if stream else "idle"
            print(f"| {n} | {mode} | {100 * cpu:.1f} | {100 * cpu / n:.1f} | {100 * phys:.1f} | "
                  f"{cpu / phys:.2f} | {over} |", flush=True)


if __name__ == "__main__":
    main()
