"""A flood of forged count batches on one Zenoh key: what reaches the ground station's tick, and when.

Run: ``.venv/bin/python bench/bench_inbox_flood.py [--window S]``. A Zenoh router session in this
process, three genuine detectors publishing 10 Hz count batches on their own keys from one
session, and a forger publishing as fast as asked on vehicle 1's key from another: the case the
router's access control cannot help with (a peer network without a router, or a vehicle's own
credentials stolen). The ground station's side is the real ``gcs.service.loop.Inbox`` fed by a
``safe_handler`` subscriber, and a thread that takes from it every 10 ms as the serve loop's
read phase does (one batch per key and tick at 100 Hz).

Each genuine batch carries its publish time (``t0``, ``time.monotonic`` of this process), so the
table gives, per key, how many genuine batches the tick took out of those sent and their delay
from publish to take (p50 / p99 / max, ms). Vehicle 1's genuine batches compete with the flood
for their key's bounded queue; vehicles 2 and 3 show that a flood on one key delays no other.
The first row, no flood, is the baseline of the same run. Loopback only; every loop is bounded.
"""

from __future__ import annotations

import argparse
import logging
import socket
import threading
import time

import numpy as np

from gcs.service.loop import Inbox
from protocol.session import open_session, safe_handler, session_config
from protocol.topics import CountBatch, FleetKeys, encode

KEYS = FleetKeys("flood")
RATES = (0, 1_000, 5_000, 20_000)
TICK_S = 0.01


def _free_tcp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(rate: float, window_s: float) -> dict[str, object]:
    """One row: genuine detectors and a forger at ``rate`` batches/s for ``window_s`` seconds."""
    ep = f"tcp/127.0.0.1:{_free_tcp()}"
    inbox = Inbox()
    taken: dict[int, list[float]] = {1: [], 2: [], 3: []}
    stop = threading.Event()

    def ticks() -> None:
        nxt = time.monotonic()
        while not stop.is_set():
            _, batches, _ = inbox.take(1)
            now = time.monotonic()
            for b in batches:
                if b.counts == 7:  # the genuine ones; the forger sends zero counts
                    taken[b.sysid].append(now - b.t0)
            nxt += TICK_S
            stop.wait(max(nxt - time.monotonic(), 0.0))

    sent = {1: 0, 2: 0, 3: 0}
    forged = 0
    with open_session(session_config("router", listen=[ep], connect=[])), \
            open_session(session_config("client", connect=[ep])) as station, \
            open_session(session_config("client", connect=[ep])) as genuine, \
            open_session(session_config("client", connect=[ep])) as forger:
        station.declare_subscriber(KEYS.counts(), safe_handler(CountBatch, inbox.on_counts))
        pubs = {s: genuine.declare_publisher(KEYS.counts(s)) for s in (1, 2, 3)}
        fpub = forger.declare_publisher(KEYS.counts(1))
        deadline = time.monotonic() + 10.0
        while not all(p.matching_status.matching for p in (*pubs.values(), fpub)):
            if time.monotonic() > deadline:
                raise RuntimeError("publishers never matched the station's subscriber")
            time.sleep(0.01)
        taker = threading.Thread(target=ticks, daemon=True)
        taker.start()
        t0 = time.monotonic()
        next_genuine = t0
        seq = 0
        while (now := time.monotonic()) - t0 < window_s:
            if now >= next_genuine:
                for s, p in pubs.items():
                    p.put(encode(CountBatch(sysid=s, seq=seq, t0=now, t1=now + 0.1, counts=7)))
                    sent[s] += 1
                seq += 1
                next_genuine += 0.1
            # The forger's share of this 1 ms slot, then yield: the rate is an offered rate.
            due = int(rate * (now - t0)) - forged
            for _ in range(max(due, 0)):
                fpub.put(encode(CountBatch(sysid=1, seq=10**9 + forged, t0=now, t1=now + 0.1, counts=0)))
                forged += 1
            time.sleep(0.001)
        offered_s = time.monotonic() - t0
        # The last genuine batches are given a second to arrive and be taken.
        drain = time.monotonic() + 1.0
        while time.monotonic() < drain and sum(map(len, taken.values())) < sum(sent.values()):
            time.sleep(0.01)
        stop.set()
        taker.join(5.0)
    return {"rate": rate, "forged": forged, "achieved": forged / offered_s, "sent": sent, "taken": taken,
            "dropped": inbox.dropped}


def _ms(d: list[float]) -> str:
    if not d:
        return "-"
    a = 1e3 * np.asarray(d)
    return f"{np.percentile(a, 50):.1f} / {np.percentile(a, 99):.1f} / {a.max():.1f}"


def main() -> None:
    """Print the table (Markdown)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=5.0, help="seconds per row [5]")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the Inbox's flood warnings are what is measured
    print(f"## Count-batch flood through Zenoh into the ground station's inbox ({args.window:g} s a row)")
    print()
    print("| forged/s offered | achieved | vehicle 1 taken / sent | delay p50 / p99 / max ms | "
          "vehicles 2, 3 taken / sent | delay p50 / p99 / max ms | dropped on vehicle 1's key |")
    print("|---|---|---|---|---|---|---|")
    for rate in RATES:
        r = run(rate, args.window)
        sent, taken = r["sent"], r["taken"]
        others = taken[2] + taken[3]  # type: ignore[index]
        print(f"| {rate:,} | {r['achieved']:,.0f} | {len(taken[1])} / {sent[1]} | {_ms(taken[1])} | "  # type: ignore[index]
              f"{len(others)} / {sent[2] + sent[3]} | {_ms(others)} | "  # type: ignore[index]
              f"{r['dropped'].get(KEYS.counts(1), 0):,} |")  # type: ignore[union-attr]


if __name__ == "__main__":
    main()
