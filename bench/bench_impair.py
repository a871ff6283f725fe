"""The impairment relay's cost on a UDP link: throughput and added one-way latency, no impairment.

Run: ``.venv/bin/python bench/bench_impair.py [--duration S] [--size B]``. One relay process
(``python -m radswarm_tools.impair --udp bench=127.0.0.1:0,127.0.0.1:RX``, no impairment)
serves every row. A sender in this process sends ``--size``-byte datagrams (64 by default,
about a MAVLink setpoint) for ``--duration`` s at 1 000 and 10 000 datagrams/s (paced by the
monotonic clock: sleep to the next send time, then send what is due), and as fast as it can
(``max``); a receiver in a forked child process (so that the two never share a GIL) stamps
each arrival. Each rate runs twice in the same run: straight to the receiver (``direct``,
the baseline) and through the relay.

Columns: datagrams sent and received (a loss is a kernel buffer overflow: nothing is impaired),
the rate the receiver saw (datagrams/s, first to last arrival), the one-way latency's p50 and
p99 (µs, sender's ``sendto`` to receiver's ``recv``, both on CLOCK_MONOTONIC), what the relay
adds to them (relay row minus the direct row of the same rate) and the relay's CPU time over
the row's traffic (% of one core, /proc; up to the last arrival). ``max`` floods the relay's
socket: what it does not read in time the kernel drops, so its ``received rate`` is the relay's
capacity on this machine, with the sender and the receiver competing for the same cores.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from multiprocessing.connection import Connection

import numpy as np
from benchlib import cpu_s

RATES: tuple[int | None, ...] = (1_000, 10_000, None)  # None: as fast as the sender can
HEADER = struct.Struct("<qqq")  # row, sequence number (-1: the end), send time (ns, CLOCK_MONOTONIC)
IDLE_S = 2.0  # the receiver gives up this long after the last datagram (the end marker was lost)


def _receive(sock: socket.socket, row: int, out: Connection) -> None:
    """Child process: stamp the row's datagrams until its end marker; send (seq, latency ns, arrival ns) back.

    Datagrams of other rows (the spare end markers of the one before) are skipped.
    """
    sock.settimeout(IDLE_S)
    seqs, lat, arr = [], [], []
    while True:
        try:
            data = sock.recv(65536)
        except TimeoutError:
            break
        now = time.monotonic_ns()
        of, seq, sent = HEADER.unpack_from(data)
        if of != row:
            continue
        if seq < 0:
            break
        seqs.append(seq)
        lat.append(now - sent)
        arr.append(now)
    out.send((np.array(seqs), np.array(lat), np.array(arr)))
    out.close()


def _send(sock: socket.socket, addr: tuple[str, int], row: int, rate: int | None, duration: float,
          size: int) -> int:
    pad = bytes(size - HEADER.size)
    start = time.monotonic()
    n_total = int(duration * rate) if rate else None
    seq = 0
    while True:
        now = time.monotonic()
        if rate is None:
            if now - start >= duration:
                break
            due = seq + 64  # unpaced: bursts of 64 between clock reads
        else:
            if seq >= n_total:
                break
            due = min(n_total, int((now - start) * rate) + 1)
        while seq < due:
            sock.sendto(HEADER.pack(row, seq, time.monotonic_ns()) + pad, addr)
            seq += 1
        if rate is not None and seq < n_total:
            time.sleep(max(0.0, start + seq / rate - time.monotonic()))
    for _ in range(3):  # the end marker, three times in case one overflows a buffer
        sock.sendto(HEADER.pack(row, -1, 0) + pad, addr)
    return seq


def measure(rx: socket.socket, to: tuple[str, int], row: int, rate: int | None, duration: float,
            size: int, relay_pid: int | None) -> dict[str, float]:
    """One row: send at ``rate`` to ``to``, receive on ``rx`` in a child process."""
    parent, child = mp.Pipe(duplex=False)
    proc = mp.get_context("fork").Process(target=_receive, args=(rx, row, child))
    proc.start()
    child.close()
    cpu0 = cpu_s(relay_pid) if relay_pid else 0.0
    t0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        sent = _send(tx, to, row, rate, duration, size)
    seqs, lat, arr = parent.recv()
    proc.join(10)
    # CPU over the row's traffic, up to the last arrival: the relay idles while the receiver
    # waits out a lost end marker.
    busy = arr[-1] / 1e9 - t0 if len(arr) else float("nan")
    cpu = (cpu_s(relay_pid) - cpu0) / busy if relay_pid else float("nan")
    span = (arr[-1] - arr[0]) / 1e9 if len(arr) > 1 else float("nan")
    return {"sent": sent, "received": len(seqs), "rate": (len(arr) - 1) / span,
            "p50": float(np.percentile(lat, 50)) / 1e3, "p99": float(np.percentile(lat, 99)) / 1e3,
            "cpu": 100 * cpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=3.0, help="seconds per row (default 3)")
    ap.add_argument("--size", type=int, default=64, help="datagram size, bytes (default 64)")
    args = ap.parse_args()

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.bind(("127.0.0.1", 0))
    rx_addr = rx.getsockname()
    relay = subprocess.Popen([sys.executable, "-m", "radswarm_tools.impair",
                              "--udp", f"bench=127.0.0.1:0,127.0.0.1:{rx_addr[1]}"],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert relay.stdout is not None
        ready = json.loads(relay.stdout.readline())
        relay_addr = ("127.0.0.1", int(ready["links"]["bench"]["listen"].rsplit(":", 1)[1]))
        rows = []
        for k, rate in enumerate(RATES):
            direct = measure(rx, rx_addr, 2 * k, rate, args.duration, args.size, None)
            through = measure(rx, relay_addr, 2 * k + 1, rate, args.duration, args.size, relay.pid)
            rows += [(rate, "direct", direct, None), (rate, "relay", through, direct)]
        relay.send_signal(signal.SIGTERM)
        final = json.loads(relay.stdout.read().strip().splitlines()[-1])["links"]["bench"]["a_to_b"]
    finally:
        if relay.poll() is None:
            relay.kill()
        relay.wait(10)
    print(f"UDP relay, {args.size}-byte datagrams, {args.duration:g} s per row, no impairment; "
          f"{os.cpu_count()} CPUs\n")
    print("| rate (/s) | path | sent | received | received rate (/s) | p50 (µs) | p99 (µs) "
          "| added p50 (µs) | added p99 (µs) | relay CPU (% core) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for rate, path, r, base in rows:
        added = (f"{r['p50'] - base['p50']:.0f} | {r['p99'] - base['p99']:.0f}" if base else "- | -")
        cpu = f"{r['cpu']:.0f}" if path == "relay" else "-"
        print(f"| {rate or 'max'} | {path} | {r['sent']} | {r['received']} | {r['rate']:.0f} "
              f"| {r['p50']:.0f} | {r['p99']:.0f} | {added} | {cpu} |")
    print(f"\nrelay counters: {final['packets_in']} in, {final['packets_out']} out, "
          f"{final['dropped']} dropped, {final['errors']} errors")


if __name__ == "__main__":
    main()
