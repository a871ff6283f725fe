"""A hot mission through the fault-injection relay, at a grid of loss and delay: does it still decide safely?

Run: ``.venv/bin/python bench/bench_impaired_mission.py [--quick] [--seed N] [--out DIR]``
(Linux: reads /proc/stat). Each row is the mission of ``tests/test_e2e_impaired.py``: a Zenoh
router in this process (recording every sample into the row's ``zenoh.jsonl``), one
``python -m radswarm_tools.impair``, one ``sitl-sim --vehicles 3`` and one ``gcs serve --out``
(``configs/sim.toml`` on free ports, the source four times the paper's, a = 6.8e4, so that a
hot decision comes early and near certain), each started fresh. Every MAVLink link (vehicle K's
offboard link, which sitl-sim sends to the relay, forwarded to where gcs serve listens, the
replies back) loses the row's fraction of its datagrams, each way, and every datagram that
gets through is delayed by the row's delay +- jitter (uniform); the Zenoh TCP of sitl-sim and of
gcs serve (one relay link each) gets the same delay and jitter and no loss (the relay's TCP
never loses bytes). The relay is seeded (``--seed``, the same for every row). A row ends when
gcs serve exits: decided, the team home and landing (``on_decision = "land"``); 120 s without
that ends it as failed. ``gcs report`` then judges the row from its tlogs and recording.

Grid: loss 0, 10, 20, 30 % x delay 0 and 50 +- 20 ms (``--quick``: 0 % at 0 ms and 20 % at
50 +- 20 ms).

Columns: loss (% of datagrams, each way, MAVLink only), delay and jitter (ms, one way, every
link); decided: the decision and its time after the detection window opened (s, the station's
``decided_at_s``); the closest approaches from ``summary.json`` (m): between two airborne
vehicles (against d1 = 1.5 m) and vehicle to target at any time (against d2 = 0.5 m); link
losses gcs serve logged ("link lost": a heartbeat silent for ``safety.link_loss_s`` = 3.5 s);
the longest gap between two heartbeats the station received from one vehicle (s, tlogs, worst
vehicle); the MAVLink datagrams the relay dropped and forwarded (all three links, both ways,
its final counters) and the dropped fraction of the datagrams it received; the run's wall time,
start of the processes to gcs serve's exit (s); the host's steal over the row (``/proc/stat``,
s, every CPU).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchlib import free_base, steal_s

from gcs.service.recorder import Recorder
from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, decode

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
N_VEHICLES = 3
SOURCE_A = 6.8e4  # source intensity of eq. (1), 4 x the paper's
ROW_TIMEOUT_S = 120.0
GRID: tuple[tuple[float, float, float], ...] = tuple(  # (loss, delay s, jitter s)
    (loss, delay, jitter) for loss in (0.0, 0.1, 0.2, 0.3) for delay, jitter in ((0.0, 0.0), (0.05, 0.02)))
QUICK_GRID = ((0.0, 0.0, 0.0), (0.2, 0.05, 0.02))


@dataclass(frozen=True)
class Row:
    loss: float
    delay_s: float
    jitter_s: float
    decision: str
    decided_at_s: float | None
    min_inter_vehicle_m: float | None
    min_vehicle_target_m: float | None
    link_losses: int
    max_heartbeat_gap_s: float | None
    received: int
    dropped: int
    forwarded: int
    wall_s: float
    steal_s: float


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stop(proc: subprocess.Popen[Any], sig: int = signal.SIGINT, grace_s: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _config(out: Path, gcs_base: int, zenoh_ep: str) -> Path:
    text = (ROOT / "configs" / "sim.toml").read_text()
    for k in range(N_VEHICLES):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{gcs_base + k}")
    text = text.replace("tcp/127.0.0.1:7447", zenoh_ep).replace("a = 1.7e4", f"a = {SOURCE_A:.1e}")
    path = out / "config.toml"
    path.write_text(text)
    return path


def fly(loss: float, delay_s: float, jitter_s: float, seed: int, out: Path) -> Row:
    """One mission through the relay at this impairment; its row."""
    out.mkdir(parents=True, exist_ok=True)
    sitl_base = free_base(N_VEHICLES)
    gcs_base = free_base(N_VEHICLES)
    while abs(gcs_base - sitl_base) < N_VEHICLES:
        gcs_base = free_base(N_VEHICLES)
    router_port = _free_tcp_port()
    scenario = out / "impair.toml"
    scenario.write_text("".join(f'[[phase]]\nlink = "mav{k}"\nloss = {loss}\n\n'
                                for k in range(1, N_VEHICLES + 1)))
    relay_cmd = [sys.executable, "-m", "radswarm_tools.impair", "--seed", str(seed), "--delay", str(delay_s),
                 "--jitter", str(jitter_s), "--scenario", str(scenario),
                 "--tcp", f"zenoh_sitl=127.0.0.1:0,127.0.0.1:{router_port}",
                 "--tcp", f"zenoh_gcs=127.0.0.1:0,127.0.0.1:{router_port}"]
    relay_cmd += [a for k in range(N_VEHICLES)
                  for a in ("--udp", f"mav{k + 1}=127.0.0.1:{sitl_base + k},127.0.0.1:{gcs_base + k}")]
    last: list[Detection] = []

    def on_detection(sample: Any) -> None:
        d = decode(sample.payload.to_bytes(), Detection)
        if not isinstance(d, DecodeError):
            last[:] = [d]

    steal0 = steal_s()
    procs: list[subprocess.Popen[Any]] = []
    final: dict[str, Any] = {}
    t_start = time.monotonic()
    t_end = t_start
    router_cfg = session_config("router", connect=(), listen=(f"tcp/127.0.0.1:{router_port}",))
    with open_session(router_cfg) as router, Recorder(router, "default", out), \
            open(out / "impair.log", "wb") as relay_err:
        router.declare_subscriber("radswarm/default/detection", on_detection)
        relay = subprocess.Popen(relay_cmd, stdout=subprocess.PIPE, stderr=relay_err, text=True)
        try:
            assert relay.stdout is not None
            ready = json.loads(relay.stdout.readline())
            ports = {name: int(v["listen"].rsplit(":", 1)[1]) for name, v in ready["links"].items()}
            config = _config(out, gcs_base, f"tcp/127.0.0.1:{ports['zenoh_gcs']}")
            with open(out / "sitl-sim.log", "wb") as sitl_log, open(out / "gcs-serve.log", "wb") as serve_log:
                procs.append(subprocess.Popen(
                    [str(BIN / "sitl-sim"), "--vehicles", str(N_VEHICLES), "--base-port", str(sitl_base),
                     "--gcs-port", str(_free_udp_port()), "--source-intensity", repr(SOURCE_A),
                     "--zenoh", f"tcp/127.0.0.1:{ports['zenoh_sitl']}"],
                    stdout=sitl_log, stderr=subprocess.STDOUT))
                serve = subprocess.Popen(
                    [str(BIN / "gcs"), "serve", "--config", str(config), "--out", str(out)],
                    stdout=serve_log, stderr=subprocess.STDOUT)
                procs.append(serve)
            with contextlib.suppress(subprocess.TimeoutExpired):
                serve.wait(ROW_TIMEOUT_S)
            t_end = time.monotonic()
        finally:
            for p in reversed(procs):
                _stop(p)
            _stop(relay, signal.SIGTERM, 10.0)
            lines = relay.stdout.read().strip().splitlines() if relay.stdout else []
            if lines and json.loads(lines[-1]).get("final"):
                final = json.loads(lines[-1])["links"]
    steal = steal_s() - steal0
    report = subprocess.run([str(BIN / "gcs"), "report", str(out), "--scenario", "paper", "--d1", "1.5",
                             "--d2", "0.5"], capture_output=True, text=True, timeout=300)
    summary = json.loads((out / "summary.json").read_text()) if report.returncode == 0 else {}
    mav = [final[f"mav{k}"][d] for k in range(1, N_VEHICLES + 1) for d in ("a_to_b", "b_to_a")] \
        if final else []
    gaps = [v["max_heartbeat_gap_s"] for v in summary.get("vehicles", {}).values()
            if v.get("max_heartbeat_gap_s") is not None]
    d = last[0] if last else None
    return Row(loss, delay_s, jitter_s, decision=d.decision if d else "none",
               decided_at_s=d.decided_at_s if d else None,
               min_inter_vehicle_m=summary.get("min_inter_vehicle_m"),
               min_vehicle_target_m=summary.get("min_vehicle_target_m"),
               link_losses=(out / "gcs-serve.log").read_text().count("link lost"),
               max_heartbeat_gap_s=max(gaps) if gaps else None,
               received=sum(c["packets_in"] for c in mav), dropped=sum(c["dropped"] for c in mav),
               forwarded=sum(c["packets_out"] for c in mav),
               wall_s=t_end - t_start, steal_s=steal)


def _m(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="two rows: no impairment, and 20 %% loss at 50 +- 20 ms")
    ap.add_argument("--seed", type=int, default=11, help="the relay's seed (default 11)")
    ap.add_argument("--out", type=Path, default=None,
                    help="keep each row's run directory under DIR (default: a temporary directory)")
    args = ap.parse_args()
    grid = QUICK_GRID if args.quick else GRID
    with tempfile.TemporaryDirectory(prefix="bench-impaired-") as tmp:
        base = args.out or Path(tmp)
        rows = []
        for k, (loss, delay, jitter) in enumerate(grid):
            rows.append(fly(loss, delay, jitter, args.seed, base / f"row{k}-loss{loss:g}-delay{delay:g}"))
            print(f"row {k + 1}/{len(grid)} done", file=sys.stderr, flush=True)
    print(f"hot mission (a = {SOURCE_A:.1e}) through the relay, seed {args.seed}, d1 1.5 m, d2 0.5 m, "
          f"link_loss_s 3.5 s; {os.cpu_count()} CPUs\n")
    print("| loss (%) | delay (ms) | jitter (ms) | decided (after window opened) | min inter-vehicle (m) "
          "| min vehicle-target (m) | link losses | max heartbeat gap (s) | relay dropped / forwarded "
          "| dropped (%) | run (s) | steal (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        decided = r.decision if r.decided_at_s is None else f"{r.decision} at {r.decided_at_s:.1f} s"
        frac = 100 * r.dropped / r.received if r.received else float("nan")
        gap = "-" if r.max_heartbeat_gap_s is None else f"{r.max_heartbeat_gap_s:.2f}"
        print(f"| {100 * r.loss:g} | {1e3 * r.delay_s:g} | {1e3 * r.jitter_s:g} | {decided} "
              f"| {_m(r.min_inter_vehicle_m)} | {_m(r.min_vehicle_target_m)} | {r.link_losses} | {gap} "
              f"| {r.dropped:,} / {r.forwarded:,} | {frac:.1f} | {r.wall_s:.1f} | {r.steal_s:.2f} |")


if __name__ == "__main__":
    main()
