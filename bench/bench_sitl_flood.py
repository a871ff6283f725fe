"""A flood of malformed datagrams at one vehicle of ``sitl-sim``: does the physics keep real time?

Run: ``.venv/bin/python bench/bench_sitl_flood.py [--window S] [--rates 0,10000,50000,100000]``.
Linux only (reads /proc). One row per offered rate, each with a fresh ``sitl-sim --vehicles 3``
(no Zenoh) on free loopback ports. This process is the ground station: a pymavlink ``udpin``
where each vehicle sends its offboard link, and one on the GCS port, all read all the time; one
command on each offboard link pins it to this process (``sitl_sim.endpoint``). The vehicles sit
on the ground. After a 3 s warm-up a second process (the flooder) sends malformed datagrams from
a socket of its own to vehicle 1's offboard link at the offered rate for ``--window`` s: random
bytes without a MAVLink marker, truncated frames, bad CRCs and unknown message ids in turn,
seeded, paced in 1 ms slices and bounded by rate x window. Meanwhile the ground station sends a
command (REQUEST_MESSAGE, HOME_POSITION) every 0.2 s on vehicle 1's link and on vehicle 2's,
one at a time, and times its ACK (none within 1 s: a miss).

Columns: offered and achieved rate (datagrams/s); from ``sitl-sim``'s exit lines, over its whole
run: overruns, dropped simulated seconds, max lag, and vehicle 1's offboard link counters
(datagrams read, of them refused by the parser and from strangers, and dropped unread by the
kernel); ``sitl-sim`` CPU over the window (100 % is one core); host steal over the window; the
commands answered on vehicle 1's and vehicle 2's links with the median and largest round trip.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from benchlib import cpu_s, free_base, steal_s

from protocol.mavlink import connect, mavlink

SITL = str(Path(sys.executable).with_name("sitl-sim"))
RATES = (0, 10_000, 50_000, 100_000)
WARMUP_S = 3.0
COMMAND_EVERY_S = 0.2
COMMAND_TIMEOUT_S = 1.0
POOL = 4096


def malformed(rng: np.random.Generator, n: int) -> list[bytes]:
    """``n`` malformed datagrams, the four kinds in turn (as ``tests/test_sitl_robustness.py``'s flood)."""
    hb = bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mavlink.MAVLink(None, 255, 190)))
    out = []
    for k in range(n):
        kind = k % 4
        if kind == 0:
            d = rng.bytes(int(rng.integers(1, 40))).replace(b"\xfd", b"").replace(b"\xfe", b"") or b"\x00"
        elif kind == 1:
            d = hb[: int(rng.integers(1, len(hb) - 1))]
        elif kind == 2:
            b = bytearray(hb)
            b[-1] ^= 0xFF
            d = bytes(b)
        else:
            b = bytearray(hb)
            b[7:10] = int(rng.integers(20000, 0xFFFFFF)).to_bytes(3, "little")
            d = bytes(b)
        out.append(d)
    return out


def flood(target: tuple[str, int], rate: float, window: float, seed: int, ready: Any, go: Any,
          result: Any) -> None:
    """The flooder process: ``rate`` datagrams/s at ``target`` for ``window`` s; sends (sent, elapsed)."""
    pool = malformed(np.random.default_rng(seed), POOL)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.connect(target)  # send() on a connected socket: the cheapest datagram Python can send
    ready.set()
    go.wait()
    total = int(rate * window)
    sent = 0
    t0 = time.monotonic()
    end = t0 + window
    while sent < total and (now := time.monotonic()) < end:
        due = min(total, int((now - t0) * rate) + 1)
        while sent < due:
            try:
                sock.send(pool[sent % POOL])
            except OSError:
                break  # loopback refuses only for a moment (ENOBUFS): the next slice tries again
            sent += 1
        time.sleep(0.001)
    result.send((sent, time.monotonic() - t0))
    sock.close()


class Commander:
    """One command at a time on one link, every ``COMMAND_EVERY_S``; the ACK round trips."""

    def __init__(self, conn: Any, sysid: int) -> None:
        self.conn, self.sysid = conn, sysid
        self.rtts: list[float] = []
        self.sent = 0
        self._out: float | None = None
        self._next = 0.0

    def tick(self, now: float) -> None:
        if self._out is not None and now - self._out > COMMAND_TIMEOUT_S:
            self._out = None
        if self._out is None and now >= self._next:
            self.conn.mav.command_long_send(self.sysid, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                            mavlink.MAVLINK_MSG_ID_HOME_POSITION, *[math.nan] * 6)
            self.sent += 1
            self._out = now
            self._next = now + COMMAND_EVERY_S

    def on(self, msg: Any, now: float) -> None:
        if (self._out is not None and msg.get_type() == "COMMAND_ACK"
                and msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE):
            self.rtts.append(now - self._out)
            self._out = None

    def summary(self) -> str:
        if not self.rtts:
            return f"0 / {self.sent}"
        ms = 1e3 * np.array(self.rtts)
        return f"{len(ms)} / {self.sent}, {np.median(ms):.0f} / {ms.max():.0f} ms"


def pump(conns: list[Any], until: float, commanders: dict[int, Commander] | None = None) -> None:
    """Read every link until ``until`` (monotonic), running the commanders."""
    while (now := time.monotonic()) < until:
        for k, c in enumerate(conns):
            cmd = commanders.get(k) if commanders else None
            if cmd is not None:
                cmd.tick(now)
            while (m := c.recv_msg()) is not None:
                if cmd is not None:
                    cmd.on(m, time.monotonic())
        time.sleep(0.002)


def row(rate: float, window: float, seed: int) -> dict[str, Any]:
    """One fresh sitl-sim flooded at ``rate``: everything the table shows."""
    n = 3
    base, gcs = free_base(n), free_base(1)
    conns = [connect(f"udpin:127.0.0.1:{base + k}") for k in range(n)]
    gcs_conn = connect(f"udpin:127.0.0.1:{gcs}")
    proc = subprocess.Popen([SITL, "--vehicles", str(n), "--base-port", str(base), "--gcs-port", str(gcs),
                             "--zenoh", "none"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctx = mp.get_context("spawn")
    ready, go = ctx.Event(), ctx.Event()
    rx, tx = ctx.Pipe(duplex=False)
    flooder = None
    try:
        for k, c in enumerate(conns):
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
            if hb is None:
                raise RuntimeError(f"no heartbeat from vehicle {k + 1}")
            c.mav.command_long_send(k + 1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                    mavlink.MAVLINK_MSG_ID_HOME_POSITION, *[math.nan] * 6)  # pins the link
        (target,) = conns[0].clients  # pymavlink's udpin learns vehicle 1's address from its telemetry
        flooder = ctx.Process(target=flood, args=(target, rate, window, seed, ready, go, tx), daemon=True)
        flooder.start()
        if not ready.wait(30):
            raise RuntimeError("the flooder did not start")
        everyone = [*conns, gcs_conn]
        pump(everyone, time.monotonic() + WARMUP_S)
        commanders = {0: Commander(conns[0], 1), 1: Commander(conns[1], 2)}
        c0, s0, t0 = cpu_s(proc.pid), steal_s(), time.monotonic()
        go.set()
        pump(everyone, t0 + window, commanders)
        c1, s1, t1 = cpu_s(proc.pid), steal_s(), time.monotonic()
        sent, elapsed = rx.recv() if rx.poll(10) else (0, window)
    finally:
        if flooder is not None:
            flooder.join(10)
            if flooder.is_alive():
                flooder.kill()
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        for c in [*conns, gcs_conn]:
            c.close()
    stopped = re.search(r"max lag ([\d.]+) s, (\d+) overruns \(([\d.]+) s dropped\)", err or "")
    if stopped is None:
        raise RuntimeError(f"no stopped line from sitl-sim:\n{err}")
    links = {}
    for line in err.splitlines():
        _, sep, rest = line.partition("link-stats ")
        if sep:
            d = json.loads(rest)
            links[d["name"]] = d
    return {"rate": rate, "achieved": sent / elapsed, "max_lag": float(stopped.group(1)),
            "overruns": int(stopped.group(2)), "dropped_s": float(stopped.group(3)),
            "link": links["sysid 1 offboard"], "cpu": (c1 - c0) / (t1 - t0), "steal": (s1 - s0) / (t1 - t0),
            "v1": commanders[0].summary(), "v2": commanders[1].summary()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=10.0, help="flood window per row, s")
    ap.add_argument("--rates", default=",".join(str(r) for r in RATES), help="offered rates, datagrams/s")
    ap.add_argument("--seed", type=int, default=0, help="seed of the flood's datagrams")
    args = ap.parse_args()
    rates = [float(r) for r in args.rates.split(",")]
    print(f"sitl-sim --vehicles 3 under a flood at vehicle 1's offboard link, window {args.window:g} s; "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print()
    print("| offered /s | achieved /s | overruns | dropped sim s | max lag ms | read | refused | strangers "
          "| kernel drops | sitl-sim CPU % | steal ms/s | vehicle 1 commands, RTT p50 / max "
          "| vehicle 2 commands, RTT p50 / max |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for rate in rates:
        r = row(rate, args.window, args.seed)
        st = r["link"]
        print(f"| {r['rate']:,.0f} | {r['achieved']:,.0f} | {r['overruns']} | {r['dropped_s']:.3f} | "
              f"{1e3 * r['max_lag']:.0f} | {st['datagrams']:,} | {st['dropped']:,} | {st['strangers']:,} | "
              f"{st['kernel_drops']:,} | {100 * r['cpu']:.1f} | {1e3 * r['steal']:.0f} | {r['v1']} | "
              f"{r['v2']} |", flush=True)


if __name__ == "__main__":
    main()
