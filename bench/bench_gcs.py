"""Ground-station benchmarks: cycle time, networked loop and CPU, setpoint latency.

Run: ``.venv/bin/python bench/bench_gcs.py [--quick]`` (Linux: reads /proc/<pid>/stat). Three tables:

1. **Lockstep cycle time.** N = 3, 10, 50 vehicles of ``sitl_sim.lockstep.LockstepSim`` (no
   sockets, one process) fly in ``gcs.lockstep.run_lockstep`` under a station the bench builds
   and passes in, and every ``GroundStation.step`` whose team is
   the whole fleet is timed (take-off ticks left out), three ways on the same seed in the same
   process: as ``gcs serve`` runs it (formation QP on a
   ``gcs.service.formation_worker.FormationWorker`` process; the tick takes its newest result), with
   the formation solved inline every tick (what lockstep runs do), and the baseline: inline, with
   one ``gcs.core.planner.Planner`` per vehicle in a Python loop in place of the vectorised
   ``FleetPlanner``. The step includes the formation (eq. 4; inline, the team's first solve falls
   on the first full-team tick; with the worker the team holds until it arrives), assignment
   (eq. 5), the planners (eqs. 6-8) and the LRT fusion. Lockstep ticks follow each other without
   waiting, so the worker's formation is more ticks old than in real time. ``contacts`` are the
   collisions ``LockstepSim`` counted in the worker run.
2. **Networked.** ``sitl-sim --vehicles N`` and ``gcs serve --config`` as two processes on loopback,
   a Zenoh router in this process. Once the log shows the whole fleet in the team, a window of
   ``--window`` s is measured: tick compute p50 / p99 as ``gcs serve`` logs them every 5 s (the
   table gives the median of the windows' p50 and the worst window's p99), overruns per 1000
   ticks (difference of the log's counters over the window) and the CPU of each process
   (utime + stime from /proc over wall time; 100 % is one core). The window starts once the
   team's first formation has arrived (the log says so). ``links lost`` counts heartbeat
   timeouts in gcs serve's log and ``behind real time`` the times sitl-sim dropped simulated
   time, both within the window. The ``--pinned-sizes`` rows (default N = 50) confine
   gcs serve to CPU 0 and sitl-sim to CPU 1: the ground station on one core.
3. **Setpoint latency.** ``gcs.service.serve.serve`` runs in this process against ``sitl-sim`` with two
   bench-only collaborators passed in: the loop's clock remembers its last reading, which at a send
   is the tick's instant (``ServeLoop.tick`` reads its clock once, first, when the loop has just
   woken; it then sends the setpoints the previous tick computed for this instant), and the link
   factory makes links (``StampedLink``) that record, for every setpoint they send, its
   ``time_boot_ms``, its tick and the link's clock reading for that ``time_boot_ms``, just before
   ``sendto``; the window starts once the published formation holds the whole fleet. A tap
   *process* stands between ``sitl-sim`` and the ground station on every
   vehicle link, forwarding datagrams both ways. For each setpoint datagram it records two
   instants: the kernel's receive stamp (``SO_TIMESTAMPNS``: taken as the packet enters the
   receiving host's stack, the receipt at the vehicle; on loopback that is still inside the
   sender's ``sendto``, so the softirq's hand-over to the socket, normally run before that
   ``sendto`` returns, is not in it) and when the tap's ``recvmsg`` returned. The kernel stamps
   on CLOCK_REALTIME; the tap reads CLOCK_REALTIME and CLOCK_MONOTONIC back to back after
   ``recvmsg`` and carries the stamp's age over to CLOCK_MONOTONIC (one clock for all processes
   on Linux, the one the ground station stamps with). A preemption between the two reads can only
   move the stamp later, so an error overstates the latency. Setpoints are matched per vehicle by
   ``time_boot_ms`` (one per vehicle per 10 ms tick, so unambiguous). Columns: tick -> sendto
   (the sends to the vehicles before it in the loop, and any wait for the GIL), sendto -> rx stamp
   (the send path down to the receive stamp), and tick -> rx stamp, which the 2 ms p99 target is
   about. Setpoints sent and never seen by the tap are counted as lost. The last columns are the
   tap's own read lag, receive stamp -> ``recvmsg`` returned (an upper bound of the hand-over
   above): one Python process serves every link and forwards each datagram before it reads the
   next, so a tick's burst of N setpoints waits on itself there. In the field each vehicle
   receives only its own setpoint, so this lag is the tap's and is not counted. The tap's hop
   delays what ``sitl-sim`` itself receives (and its telemetry) a little; it is not in the
   measured path, but it takes CPU on the same cores. ``--rt-priority P`` repeats the table's
   runs with ``rates.loop_realtime_priority = P`` (the loop's thread under SCHED_FIFO); the row
   says whether the system granted it.

``--quick`` runs 600 lockstep ticks and N = 3 only with 8 s windows; the default runs 1200 ticks,
N = 3 and 10 networked with 15 s windows.

The machine is shared (see the load average printed first): networked numbers include
scheduling delay from whatever else runs.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import multiprocessing as mp
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager, nullcontext, suppress
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from benchlib import cpu_s, free_base, steal_s
from numpy.typing import ArrayLike, NDArray

from gcs.config import parse_config
from gcs.core.params import StationConfig
from gcs.core.planner import Planner, PlannerOutput, PlannerParams
from gcs.core.station import GroundStation, StationStep
from gcs.lockstep import run_lockstep
from gcs.service.demo import stop_process
from gcs.service.formation_worker import FormationWorker
from gcs.service.links import LinkConfig, VehicleLink
from gcs.service.loop import Clock
from gcs.service.serve import serve
from protocol.mavlink import SetpointBatch
from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Formation, decode
from protocol.world import Scenario

__all__ = ["main"]

SITL = str(Path(sys.executable).with_name("sitl-sim"))
GCS = str(Path(sys.executable).with_name("gcs"))
LOCKSTEP_SIZES = (3, 10, 50)
SET_POSITION_TARGET_LOCAL_NED = 84
TAP_RECORD = np.dtype([("k", "<u4"), ("ms", "<u4"), ("t_sock", "<f8"), ("t_read", "<f8")])
"""One setpoint seen by the tap: vehicle index, time_boot_ms, the kernel's receive stamp and the
instant the tap's ``recvmsg`` returned, both monotonic s."""
SO_TIMESTAMPNS = 35
"""Linux's socket option for a receive timestamp in ns (asm-generic value: x86_64, aarch64);
Python's socket module does not export it. The cmsg carries a ``struct timespec``."""
_LOOP_RE = re.compile(r"loop: (\d+) ticks, (\d+) overruns, tick compute p50 ([\d.]+) ms p99 ([\d.]+) ms, "
                      r"team \[([\d, ]*)\]")


# ---------------------------------------------------------------------------- helpers


def free_tcp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def udp_bound(ports: Iterable[int]) -> bool:
    """Whether every one of ``ports`` has a bound UDP socket (read from /proc, without binding)."""
    bound = set()
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        local = line.split()[1]
        bound.add(int(local.rsplit(":", 1)[1], 16))
    return all(p in bound for p in ports)


def pct(a: ArrayLike, q: float) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, q)) if a.size else float("nan")


def config_text(n: int, base_port: int, zenoh_port: int | None, on_decision: str = "hold",
                rates: str = "") -> str:
    """A deployment file for n sitl-sim vehicles on loopback; every other key the paper's default.

    ``rates``: the body of a ``[rates]`` table (e.g. ``"setpoint_hz = 50.0"``), empty for the defaults.
    """
    lines = ['fleet = "default"', f'on_decision = "{on_decision}"', ""]
    if rates:
        lines += ["[rates]", rates, ""]
    for k in range(n):
        lines += ["[[vehicles]]", f"sysid = {k + 1}", f'endpoint = "udpin:127.0.0.1:{base_port + k}"', ""]
    lines += ["[world]", 'scenario = "paper"', ""]
    if zenoh_port is not None:
        lines += ["[zenoh]", 'mode = "client"', f'endpoints = ["tcp/127.0.0.1:{zenoh_port}"]', ""]
    return "\n".join(lines)


def wait_for(cond: Any, timeout_s: float, what: str, period_s: float = 0.1) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(period_s)


@contextmanager
def zenoh_router() -> Iterator[tuple[int, zenoh.Session]]:
    """A Zenoh router in this process: its TCP port on loopback and its session."""
    port = free_tcp()
    with open_session(session_config("router", connect=(), listen=(f"tcp/127.0.0.1:{port}",))) as session:
        yield port, session


# ---------------------------------------------------------------------------- 1. lockstep


class PerVehiclePlanners:
    """The baseline: ``FleetPlanner``'s interface over one ``Planner`` per vehicle, in a loop.

    Each vehicle sees the rest of the team and the vehicles outside it as ``others``, as
    the vectorised planner does; the navigation function is shared (it is immutable).
    """

    def __init__(self, world: Scenario, params: PlannerParams) -> None:
        self.world, self.params = world, params
        self._first = Planner(world, params)
        self._planners: dict[int, Planner] = {}
        self._last: dict[int, PlannerOutput] = {}

    def reset(self, ids: Sequence[int] | None = None) -> None:
        for i in list(self._planners) if ids is None else ids:
            if i in self._planners:
                self._planners[i].reset()
            self._last.pop(i, None)

    def step(self, dt: float, ids: Sequence[int], pos_enu: ArrayLike, vel_enu: ArrayLike,
             goal_enu: ArrayLike, goal_vel_enu: ArrayLike, others_pos_enu: ArrayLike | None = None,
             target: tuple[ArrayLike, ArrayLike, float] | None = None) -> list[PlannerOutput]:
        pos, vel = np.asarray(pos_enu, float), np.asarray(vel_enu, float)
        goal, goal_vel = np.asarray(goal_enu, float), np.asarray(goal_vel_enu, float)
        outside = np.zeros((0, 3)) if others_pos_enu is None else np.asarray(others_pos_enu, float)
        outside = outside.reshape(-1, 3)
        # The neighbours' frames: where their references were heading at the start of the step
        # (FleetPlanner's rule: reference velocity plus tau_s times its acceleration).
        tau = self.params.tau_s
        ref_vel = np.array([self._last[i].vel_enu + tau * self._last[i].acc_enu if i in self._last
                            and np.linalg.norm(self._last[i].pos_enu - pos[k]) <= self.params.reanchor_m
                            else vel[k] for k, i in enumerate(ids)]).reshape(-1, 3)
        outs = []
        for k, i in enumerate(ids):
            planner = self._planners.get(i)
            if planner is None:
                planner = self._planners[i] = Planner(self.world, self.params,
                                                      navigation=self._first.navigation)
            others = np.concatenate([np.delete(pos, k, axis=0), outside])
            others_vel = np.concatenate([np.delete(ref_vel, k, axis=0), np.zeros_like(outside)])
            outs.append(planner.step(dt, pos[k], vel[k], goal[k], goal_vel[k], others, others_vel, target))
        self._last.update(zip(ids, outs, strict=True))
        return outs


class TimedStation(GroundStation):
    """A GroundStation that records (team size, step ms) per tick; optionally the baseline planner,
    optionally with the formation on ``worker``'s process (as ``gcs serve`` runs it)."""

    def __init__(self, cfg: StationConfig, per_vehicle: bool, worker: FormationWorker | None) -> None:
        super().__init__(cfg, formation_worker=worker)
        self.record: list[tuple[int, float]] = []
        self._bench_worker = worker
        if per_vehicle:
            # Bench-only: the station's planner slot takes the per-vehicle baseline.
            self._planner = PerVehiclePlanners(cfg.scenario, self.planner_params)  # type: ignore[assignment]

    def step(self, t: float, dt: float, streaming: Sequence[int], active: Sequence[int]) -> StationStep:
        c0 = time.perf_counter()
        out = super().step(t, dt, streaming, active)
        # Ticks where the team holds while its first formation is solved on the worker are
        # not ticks of the flying loop; they count as team 0.
        flying = out.formation is not None and out.formation.status != "re-planning"
        self.record.append((len(out.team) if flying else 0, (time.perf_counter() - c0) * 1e3))
        worker = self._bench_worker
        if worker is not None and not flying and self._awaiting is not None:
            # Lockstep ticks are not paced: wait (untimed) for the worker's first formation of
            # the team, for which the team would hold that long in real time.
            key = self._awaiting
            wait_for(lambda: worker.latest(key) is not None, 120.0, "the team's first formation", 0.01)
        return out


def lockstep_cycles(n: int, per_vehicle: bool, ticks: int,
                    threaded: bool = False) -> tuple[NDArray[np.float64], int]:
    """Step times (ms) of the full-team ticks of a lockstep run of n vehicles, and its contacts."""
    cfg = parse_config(config_text(n, 20000, None), where=f"<bench N={n}>")
    with FormationWorker() if threaded else nullcontext() as worker:
        station = TimedStation(cfg.station, per_vehicle, worker)
        run = run_lockstep(cfg, seed=0, max_ticks=ticks, stop_at_decision=False, station=station)
    full = np.asarray([ms for team, ms in station.record if team == n])
    return full, run.contacts


def table_lockstep(quick: bool) -> None:
    # The take-off to 2.5 m takes the first part of a run; the rest flies the full team.
    ticks = 600 if quick else 1200
    print(f"## 1. Lockstep cycle time (GroundStation.step, full-team ticks of {ticks} at 100 Hz, seed 0)")
    print()
    print("| N | ticks | formation worker (as gcs serve) median / p95 / p99 ms | "
          "inline formation median / p95 / p99 ms | per-vehicle Planner, inline, median / p95 / p99 ms | "
          "inline / worker (median) | per-vehicle / inline (median) | worker p99 in 10 ms | contacts |")
    print("|---|---|---|---|---|---|---|---|---|")

    def trio(a: NDArray[np.float64]) -> str:
        return f"{pct(a, 50):.2f} / {pct(a, 95):.2f} / {pct(a, 99):.2f}"

    for n in LOCKSTEP_SIZES:
        threaded, contacts = lockstep_cycles(n, False, ticks, threaded=True)
        fleet, _ = lockstep_cycles(n, False, ticks)
        base, _ = lockstep_cycles(n, True, ticks)
        print(f"| {n} | {threaded.size} | {trio(threaded)} | {trio(fleet)} | {trio(base)} | "
              f"{pct(fleet, 50) / pct(threaded, 50):.1f}x | {pct(base, 50) / pct(fleet, 50):.1f}x | "
              f"{'yes' if pct(threaded, 99) < 10.0 else 'NO'} | {contacts} |", flush=True)
    print()


# ---------------------------------------------------------------------------- 2. networked


def _on_cpu(cpu: int | None) -> Callable[[], None] | None:
    """A ``preexec_fn`` that confines the child process to one CPU (None: no confinement)."""
    return None if cpu is None else lambda: os.sched_setaffinity(0, {cpu})


def networked(n: int, window_s: float, tmp: Path, pinned: bool = False) -> dict[str, float]:
    """sitl-sim and gcs serve as processes; the loop's log and both processes' CPU over a window.

    ``pinned``: gcs serve on CPU 0 alone and sitl-sim on CPU 1 (the ground station on one core).
    """
    # One block for every port (separately chosen blocks may overlap); sitl-sim sends vehicle k's
    # offboard link to veh_base + k, where gcs serve listens.
    veh_base = free_base(n + 1)
    sitl_gcs = veh_base + n
    cfg_path = tmp / f"serve-{n}.toml"
    log_path = tmp / f"serve-{n}.log"
    sitl_log_path = tmp / f"sitl-{n}.log"
    with zenoh_router() as (zport, _):
        cfg_path.write_text(config_text(n, veh_base, zport))
        sitl = gcs_proc = None
        with open(log_path, "w") as log, open(sitl_log_path, "w") as sitl_log:
            try:
                gcs_proc = subprocess.Popen([GCS, "serve", "--config", str(cfg_path)],
                                            stdout=subprocess.DEVNULL, stderr=log,
                                            preexec_fn=_on_cpu(0 if pinned else None))
                # The vehicles' ephemeral source ports must not take the ground station's ports first.
                wait_for(lambda: gcs_proc.poll() is None and udp_bound(range(veh_base, veh_base + n)), 30.0,
                         "gcs serve's link ports")
                sitl = subprocess.Popen([SITL, "--vehicles", str(n), "--base-port", str(veh_base),
                                         "--gcs-port", str(sitl_gcs), "--zenoh", f"tcp/127.0.0.1:{zport}",
                                         "--seed", "0"],
                                        stdout=subprocess.DEVNULL, stderr=sitl_log,
                                        preexec_fn=_on_cpu(1 if pinned else None))

                def loop_lines() -> list[tuple[int, int, float, float, int]]:
                    out = []
                    for m in _LOOP_RE.finditer(log_path.read_text()):
                        team = [s for s in m.group(5).split(",") if s.strip()]
                        out.append((int(m.group(1)), int(m.group(2)), float(m.group(3)), float(m.group(4)),
                                    len(team)))
                    return out

                def alive() -> bool:
                    for p, name in ((sitl, "sitl-sim"), (gcs_proc, "gcs serve")):
                        if p is None or p.poll() is not None:
                            raise RuntimeError(f"{name} exited with {p.returncode}; log {log_path}")
                    return True

                wait_for(lambda: alive() and any(ln[4] == n for ln in loop_lines()), 60.0 + 3.0 * n,
                         f"the whole team of {n} in gcs serve's log")
                ready = f"formation for {n} vehicle(s) ready"
                wait_for(lambda: alive() and ready in log_path.read_text(), 60.0, "the team's formation")
                start = len(loop_lines())
                gcs_at, sitl_at = len(log_path.read_text()), len(sitl_log_path.read_text())
                cpus = {0} if pinned else None
                c_gcs0, c_sitl0, t0 = cpu_s(gcs_proc.pid), cpu_s(sitl.pid), time.monotonic()
                steal0 = steal_s(cpus)
                wait_for(lambda: alive() and time.monotonic() - t0 >= window_s, window_s + 5, "the window",
                         0.5)
                c_gcs1, c_sitl1, t1 = cpu_s(gcs_proc.pid), cpu_s(sitl.pid), time.monotonic()
                steal1 = steal_s(cpus)
                links_lost = log_path.read_text()[gcs_at:].count("link lost")
                sitl_behind = sitl_log_path.read_text()[sitl_at:].count("behind real time")
                wait_for(lambda: alive() and len(loop_lines()) > start + 1, 12.0, "the next loop log line")
                lines = loop_lines()
            finally:
                for p in (gcs_proc, sitl):
                    if p is not None:
                        stop_process(p, 20.0)
    window = lines[start - 1:]
    first, last = window[0], window[-1]
    full = [ln for ln in window[1:] if ln[4] == n]
    return {
        "ticks": last[0] - first[0],
        "overruns_per_1000": 1000.0 * (last[1] - first[1]) / max(1, last[0] - first[0]),
        "p50_ms": float(np.median([ln[2] for ln in full])) if full else float("nan"),
        "p99_ms": max(ln[3] for ln in full) if full else float("nan"),
        "windows": len(full),
        "gcs_cpu": (c_gcs1 - c_gcs0) / (t1 - t0),
        "sitl_cpu": (c_sitl1 - c_sitl0) / (t1 - t0),
        "links_lost": links_lost,
        "sitl_behind": sitl_behind,
        "steal_ms_per_s": 1e3 * (steal1 - steal0) / (t1 - t0),
    }


def table_networked(sizes: Sequence[int], pinned_sizes: Sequence[int], window_s: float, tmp: Path) -> None:
    print(f"## 2. Networked: `gcs serve` against `sitl-sim` on loopback ({window_s:g} s window, 100 Hz loop)")
    print()
    print("| N | CPUs | ticks | tick compute p50 ms | p99 ms (worst 5 s window) | overruns / 1000 ticks | "
          "links lost | gcs serve CPU % | sitl-sim CPU % | sitl-sim behind real time | "
          "host steal ms/s (gcs serve's CPUs) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    runs = [(n, False) for n in sizes]
    if (os.cpu_count() or 1) >= 2:
        runs += [(n, True) for n in pinned_sizes]
    for n, pinned in runs:
        r = networked(n, window_s, tmp, pinned)
        cpus = "gcs serve on CPU 0, sitl-sim on CPU 1" if pinned else "shared"
        print(f"| {n} | {cpus} | {r['ticks']:.0f} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | "
              f"{r['overruns_per_1000']:.1f} | {r['links_lost']:.0f} | {100 * r['gcs_cpu']:.1f} | "
              f"{100 * r['sitl_cpu']:.1f} | {r['sitl_behind']:.0f} times | {r['steal_ms_per_s']:.1f} |",
              flush=True)
    print()


# ---------------------------------------------------------------------------- 3. latency


def tap_main(links: list[tuple[int, int, int]], stop: Any, out_path: str) -> None:
    """Forward every vehicle link both ways: vehicle -> ``listen`` port, ``upstream`` port -> gcs port.

    Runs in its own process so its timestamps do not wait for the ground station's GIL. Appends
    (vehicle index, time_boot_ms, monotonic at receipt) of every SET_POSITION_TARGET_LOCAL_NED
    coming from the ground station to ``out_path`` as it goes (``TAP_RECORD``), until ``stop``.
    """
    # If the parent has to terminate it, say where it was.
    faulthandler.register(signal.SIGTERM, chain=True)
    out = open(out_path, "wb", buffering=0)  # noqa: SIM115 - written to until the loop ends
    from_vehicle, to_gcs, vehicle_addr = [], [], [None] * len(links)
    for listen_port, upstream_port, gcs_port in links:
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a.bind(("127.0.0.1", listen_port))
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        b.bind(("127.0.0.1", upstream_port))
        b.connect(("127.0.0.1", gcs_port))
        b.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        # Non-blocking: poll also reports a socket whose ICMP error a send has consumed since.
        a.setblocking(False)
        b.setblocking(False)
        from_vehicle.append(a)
        to_gcs.append(b)
    anc_size = socket.CMSG_SPACE(struct.calcsize("@ll"))
    index = {s.fileno(): (k, True) for k, s in enumerate(from_vehicle)}
    index.update({s.fileno(): (k, False) for k, s in enumerate(to_gcs)})
    poller = select.poll()
    for fd in index:
        poller.register(fd, select.POLLIN)
    while not stop.is_set():
        for fd, _ in poller.poll(100):
            k, up = index[fd]
            if up:
                try:
                    data, addr = from_vehicle[k].recvfrom(65535)
                except (BlockingIOError, ConnectionRefusedError):
                    continue
                vehicle_addr[k] = addr
                # Refused while the ground station is not listening yet; the vehicle repeats itself.
                with suppress(BlockingIOError, ConnectionRefusedError):
                    to_gcs[k].send(data)
                continue
            try:
                data, anc, _, _ = to_gcs[k].recvmsg(65535, anc_size)
            except (BlockingIOError, ConnectionRefusedError):
                continue
            # The kernel stamps on CLOCK_REALTIME; read both clocks back to back and carry the
            # socket's age over to CLOCK_MONOTONIC, the clock the ground station stamps with.
            real_ns, t_read = time.time_ns(), time.monotonic()
            # With the option set the kernel stamps every datagram (an unstamped one at recvmsg).
            stamp = next(p for level, kind, p in anc if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS)
            sec, nsec = struct.unpack_from("@ll", stamp)
            t_sock = t_read - 1e-9 * (real_ns - (sec * 1_000_000_000 + nsec))
            # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes), payload;
            # SET_POSITION_TARGET_LOCAL_NED's payload starts with time_boot_ms (uint32).
            if len(data) >= 14 and data[0] == 0xFD and int.from_bytes(data[7:10], "little") == \
                    SET_POSITION_TARGET_LOCAL_NED:
                out.write(struct.pack("<IIdd", k, struct.unpack_from("<I", data, 10)[0], t_sock, t_read))
            if vehicle_addr[k] is not None:
                with suppress(BlockingIOError, ConnectionRefusedError):
                    from_vehicle[k].sendto(data, vehicle_addr[k])
    out.close()


class LastReading:
    """``time.monotonic``, remembering its first reading and each thread's last one (s)."""

    def __init__(self) -> None:
        self.first: float | None = None
        self._last = threading.local()

    def __call__(self) -> float:
        t = self._last.t = time.monotonic()
        if self.first is None:
            self.first = t
        return t

    @property
    def last(self) -> float:
        """The calling thread's last reading."""
        return float(self._last.t)


def latency(n: int, window_s: float, tmp: Path, rt_priority: int = 0) -> dict[str, Any]:
    """In-process serve, real sitl-sim, a tap process between them; per-setpoint latencies, ms.

    ``rt_priority``: ``rates.loop_realtime_priority``; the loop thread's policy as it ran is in
    the result's ``fifo``.
    """
    # One block for every port: vehicles -> tap (n), ground station (n), tap -> ground station (n),
    # the vehicles' GCS link (1).
    veh_base = free_base(3 * n + 1)
    gcs_base, up_base, sitl_gcs = veh_base + n, veh_base + 2 * n, veh_base + 3 * n
    sent: list[tuple[int, int, float, float]] = []  # (sysid, time_boot_ms, tick monotonic, sendto monotonic)
    team_size = [0]
    measuring = threading.Event()
    # The loop reads its clock once per tick, first (ServeLoop.tick): at a send, its last reading
    # is the tick's instant.
    loop_clock = LastReading()

    class StampedLink(VehicleLink):
        """A link that records every setpoint it sends while measuring.

        ``VehicleLink.send_from`` reads the link's clock for the frame's ``time_boot_ms`` (ms since
        the clock's first reading, in the constructor) just before its ``sendto``: the send's
        instant is that reading, the last one on the loop's thread.
        """

        def __init__(self, cfg: LinkConfig) -> None:
            self.stamps = LastReading()
            super().__init__(cfg, clock=self.stamps)

        def send_from(self, batch: SetpointBatch, k: int) -> None:
            super().send_from(batch, k)
            if measuring.is_set():
                t = self.stamps.last
                sent.append((self.cfg.sysid, int((t - self.stamps.first) * 1000), loop_clock.last, t))

    def on_formation(sample: zenoh.Sample) -> None:
        f = decode(sample.payload.to_bytes(), Formation)
        if not isinstance(f, DecodeError):
            team_size[0] = len(f.sysids)

    ctx = mp.get_context("spawn")
    tap_stop = ctx.Event()
    out_path = str(tmp / f"tap-{n}.bin")
    tap = ctx.Process(target=tap_main, daemon=True, args=(
        [(veh_base + k, up_base + k, gcs_base + k) for k in range(n)], tap_stop, out_path))
    stop = threading.Event()
    sitl = th = None
    with zenoh_router() as (zport, router):
        rates = f"loop_realtime_priority = {rt_priority}" if rt_priority else ""
        cfg = parse_config(config_text(n, gcs_base, zport, rates=rates), where=f"<bench latency N={n}>")
        router.declare_subscriber(cfg.keys.formation, on_formation)
        try:
            tap.start()
            wait_for(lambda: tap.is_alive() and udp_bound(range(veh_base, veh_base + n)), 30.0, "the tap")
            th = threading.Thread(target=serve, args=(cfg,), name="serve", daemon=True,
                                  kwargs={"stop": stop, "link_factory": StampedLink,
                                          "clock": Clock(monotonic=loop_clock)})
            th.start()
            wait_for(lambda: th.is_alive() and udp_bound(range(gcs_base, gcs_base + n)), 30.0,
                     "the ground station's link ports")
            sitl = subprocess.Popen([SITL, "--vehicles", str(n), "--base-port", str(veh_base),
                                     "--gcs-port", str(sitl_gcs), "--zenoh", f"tcp/127.0.0.1:{zport}",
                                     "--seed", "0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

            def full_team() -> bool:
                if sitl.poll() is not None or not th.is_alive() or not tap.is_alive():
                    raise RuntimeError("sitl-sim, serve or the tap ended during bring-up")
                return team_size[0] == n

            wait_for(full_team, 60.0 + 3.0 * n, f"all {n} vehicles in the formation")
            assert th.native_id is not None
            loop_policy = os.sched_getscheduler(th.native_id)
            measuring.set()
            t0 = time.monotonic()
            wait_for(lambda: time.monotonic() - t0 >= window_s, window_s + 5, "the window", 0.5)
            measuring.clear()
        finally:
            stop.set()
            if th is not None:
                th.join(60.0)
            if sitl is not None:
                stop_process(sitl, 10.0)
            tap_stop.set()
            tap.join(10.0)
            if tap.is_alive():
                print("bench_gcs: the tap did not stop within 10 s; terminating it", file=sys.stderr)
                tap.terminate()
                tap.join(5.0)
            if tap.is_alive():
                tap.kill()
                tap.join(5.0)
    if not Path(out_path).exists():
        raise RuntimeError(f"the tap process failed (exit code {tap.exitcode})")
    rec = np.fromfile(out_path, dtype=TAP_RECORD)
    got = {(int(k) + 1, int(ms)): (float(ts), float(tr))
           for k, ms, ts, tr in zip(rec["k"], rec["ms"], rec["t_sock"], rec["t_read"], strict=True)}
    tick_send, send_sock, tick_sock, sock_read = [], [], [], []
    lost = 0
    for sysid, ms, t_tick, t_send in sent:
        seen = got.get((sysid, ms))
        if seen is None:
            lost += 1
            continue
        t_sock, t_read = seen
        tick_send.append(1e3 * (t_send - t_tick))
        send_sock.append(1e3 * (t_sock - t_send))
        tick_sock.append(1e3 * (t_sock - t_tick))
        sock_read.append(1e3 * (t_read - t_sock))
    fifo = loop_policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
    return {"setpoints": len(sent), "lost": lost, "fifo": fifo,
            "tick_send": np.asarray(tick_send), "send_sock": np.asarray(send_sock),
            "tick_sock": np.asarray(tick_sock), "sock_read": np.asarray(sock_read)}


def table_latency(sizes: Sequence[int], window_s: float, tmp: Path, rt_priority: int) -> None:
    print(f"## 3. Setpoint latency, loop tick -> the kernel's receive stamp at the vehicle "
          f"(loopback, {window_s:g} s window)")
    print()
    print("| N | setpoints | lost | tick->sendto p50 ms | p99 ms | sendto->rx stamp p50 ms | p99 ms | "
          "tick->rx stamp p50 ms | p99 ms | max ms | p99 <= 2 ms | tap's read lag p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    runs = [(n, 0) for n in sizes] + ([(n, rt_priority) for n in sizes] if rt_priority else [])
    for n, prio in runs:
        r = latency(n, window_s, tmp, prio)
        a, b, c, d = r["tick_send"], r["send_sock"], r["tick_sock"], r["sock_read"]
        label = str(n) if not prio else f"{n}, loop SCHED_FIFO {prio}" if r["fifo"] \
            else f"{n}, SCHED_FIFO {prio} refused"
        print(f"| {label} | {r['setpoints']} | {r['lost']} | {pct(a, 50):.3f} | {pct(a, 99):.3f} | "
              f"{pct(b, 50):.3f} | {pct(b, 99):.3f} | {pct(c, 50):.3f} | {pct(c, 99):.3f} | "
              f"{pct(c, 100):.3f} | {'yes' if pct(c, 99) <= 2.0 else 'NO'} | "
              f"{pct(d, 50):.3f} | {pct(d, 99):.3f} |", flush=True)
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run: fewer ticks, short windows, N = 3 only")
    ap.add_argument("--window", type=float, default=None, help="networked measuring window, s")
    ap.add_argument("--skip", default="", help="tables to skip, comma separated (1, 2, 3)")
    ap.add_argument("--pinned-sizes", default=None,
                    help="team sizes of table 2 run with gcs serve on CPU 0 and sitl-sim on CPU 1, comma "
                         "separated (default 50; --quick none)")
    ap.add_argument("--net-sizes", default=None,
                    help="team sizes of tables 2 and 3, comma separated (default 3,10; --quick 3)")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="also run table 3 with rates.loop_realtime_priority = this (1-99; needs "
                         "CAP_SYS_NICE or ulimit -r; the row says if it was refused)")
    args = ap.parse_args()
    if not 0 <= args.rt_priority <= 99:
        ap.error(f"--rt-priority {args.rt_priority}: must be 0-99")
    # The lockstep take-off of 50 vehicles grazes obstacles; counted in table 1, not logged.
    logging.getLogger("sitl_sim").setLevel(logging.ERROR)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    window = args.window if args.window is not None else 8.0 if args.quick else 15.0
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    net_sizes = tuple(int(x) for x in args.net_sizes.split(",")) if args.net_sizes else (3,) if args.quick \
        else (3, 10)
    pinned_sizes = tuple(int(x) for x in args.pinned_sizes.split(",") if x.strip()) \
        if args.pinned_sizes is not None else () if args.quick else (50,)
    print(f"bench_gcs: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, "
          f"{'quick' if args.quick else 'full'} run")
    print()
    if "1" not in skip:
        table_lockstep(args.quick)
    with tempfile.TemporaryDirectory(prefix="bench_gcs-") as tmp:
        if "2" not in skip:
            table_networked(net_sizes, pinned_sizes, window, Path(tmp))
        if "3" not in skip:
            table_latency(net_sizes, window, Path(tmp), args.rt_priority)


if __name__ == "__main__":
    main()
