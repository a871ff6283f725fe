"""The dashboard page's frame time in headless Chromium, at 3 and 50 vehicles with 10 Hz state.

Run: ``.venv/bin/python bench/bench_dashboard_page.py [--seconds S] [--vehicles 3 50]``. A Zenoh
router in this process; a synthetic fleet publishing from one client session at 10 Hz what
``gcs serve`` publishes (every vehicle's ``VehicleState``, the target track, the formation and
the detection, threshold null for the first half of the window and finite after); the real
``gcs dashboard`` on that router; the page in Debian's ``chromium`` (Playwright), 1400 x 1000,
d1/d2 rings on. After a warm-up the page's own counters (``window.dashboard.stats``, taken with
``performance.now()`` in its ``requestAnimationFrame`` callback) give, per fleet size:

- *work*: the callback's time, ms (parse the events that arrived since the last frame, draw the
  top view, the charts when a detection arrived, and the text panels every 250 ms);
- *interval*: the time between frames, ms (16.7 at 60 Hz: the page keeps up when it stays so);
- events per second that reached the page.

The load average and the hypervisor's steal over the run are printed with the table.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from benchlib import steal_s

from protocol.session import open_session, session_config
from protocol.topics import Detection, FleetKeys, Formation, TargetTrack, VehicleState, encode

KEYS = FleetKeys("bench")
JSON = zenoh.Encoding.APPLICATION_JSON
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
RATE_HZ = 10.0
WARMUP_S = 4.0


def _free_tcp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def publish(session: zenoh.Session, n: int, stop: threading.Event) -> None:
    """``n`` vehicles circling a moving target, at ``RATE_HZ``, until ``stop``."""
    pubs = {s: session.declare_publisher(KEYS.state(s), encoding=JSON) for s in range(1, n + 1)}
    track = session.declare_publisher(KEYS.target_track, encoding=JSON)
    formation = session.declare_publisher(KEYS.formation, encoding=JSON)
    detection = session.declare_publisher(KEYS.detection, encoding=JSON)
    t0 = time.time()
    k = 0
    while not stop.is_set():
        t = time.time() - t0
        tx, ty = 3.0 * math.cos(0.1 * t), 3.0 * math.sin(0.1 * t)
        goals = []
        for s, pub in pubs.items():
            a = 2 * math.pi * s / n + 0.3 * t
            r = 1.5 + 7.0 * s / n  # rings out to 8.5 m: every marker apart, trails crossing
            x, y = tx + r * math.cos(a), ty + r * math.sin(a)
            goals.append((tx + r * math.cos(a + 0.1), ty + r * math.sin(a + 0.1), 1.0))
            pub.put(encode(VehicleState(
                t=t, sysid=s, pos_enu=(x, y, 1.0),
                vel_enu=(-0.3 * r * math.sin(a), 0.3 * r * math.cos(a), 0.0),
                yaw_enu=a + math.pi / 2, armed=True, mode="OFFBOARD", link_up=True, in_formation=True,
                goal_enu=goals[-1], phi=0.01)))
        track.put(encode(TargetTrack(t=t, pos_enu=(tx, ty, 0.0), vel_enu=(-0.3 * math.sin(0.1 * t),
                                                                         0.3 * math.cos(0.1 * t), 0.0))))
        formation.put(encode(Formation(t=t, sysids=list(pubs), goals_enu=goals, status="solved",
                                       solve_ms=1.0)))
        elapsed = t % 50.0
        detection.put(encode(Detection(
            t=t, elapsed_s=elapsed, deadline_s=50.0, statistic=0.1 * elapsed * math.sin(elapsed),
            threshold=None if elapsed < 25 else 2.0, feasible=elapsed >= 25, pfa_bound=1e-3,
            pmd_bound=max(1.0 - elapsed / 50.0, 1e-3), pmd_bound_projected=0.01)))
        k += 1
        delay = t0 + k / RATE_HZ - time.time()
        if delay > 0:
            stop.wait(delay)


def measure(browser: object, zenoh_ep: str, n: int, seconds: float, tmp: Path,
            shots: Path | None) -> dict[str, float]:
    """One fleet size: the page's frame statistics over ``seconds`` after the warm-up."""
    port = _free_tcp()
    log = tmp / f"dashboard-{n}.log"
    gcs = str(Path(sys.executable).with_name("gcs"))
    proc = subprocess.Popen([gcs, "dashboard", "--connect", zenoh_ep, "--fleet", KEYS.fleet,
                             "--dashboard", f"127.0.0.1:{port}"],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)
    stop = threading.Event()
    try:
        deadline = time.monotonic() + 15
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise SystemExit(f"gcs dashboard did not start: {log.read_text()}") from None
                time.sleep(0.1)
        with open_session(session_config("client", connect=(zenoh_ep,))) as session:
            feeder = threading.Thread(target=publish, args=(session, n, stop), daemon=True)
            feeder.start()
            page = browser.new_page(viewport={"width": 1400, "height": 1000})  # type: ignore[attr-defined]
            page.goto(f"http://127.0.0.1:{port}/")
            page.check("#rings")
            page.wait_for_function(f"() => window.dashboard && window.dashboard.model.vehicles.size >= {n}",
                                   timeout=30_000)
            time.sleep(WARMUP_S)
            page.evaluate("() => window.dashboard.resetStats()")
            time.sleep(seconds)
            s = page.evaluate("""() => { const s = window.dashboard.stats;
                return {frames: s.frames, events: s.events, work: s.work.slice(),
                        interval: s.interval.slice()}; }""")
            if shots is not None:
                page.screenshot(path=str(shots / f"dashboard-{n}.png"))
            page.close()
            stop.set()
            feeder.join(5)
    finally:
        stop.set()
        proc.terminate()
        proc.wait(10)
    work, interval = np.asarray(s["work"]), np.asarray(s["interval"])
    return {"n": n, "frames": s["frames"], "events_s": s["events"] / seconds,
            "work_mean": float(work.mean()), "work_p95": float(np.percentile(work, 95)),
            "work_max": float(work.max()), "int_mean": float(interval.mean()),
            "int_p95": float(np.percentile(interval, 95)), "fps": s["frames"] / seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured time per fleet size (s)")
    ap.add_argument("--vehicles", type=int, nargs="+", default=[3, 50])
    ap.add_argument("--screenshots", type=Path, help="save the page of each fleet size in this folder")
    args = ap.parse_args()
    exe = os.environ.get("RADSWARM_CHROMIUM") or shutil.which("chromium")
    if exe is None:
        raise SystemExit("needs Debian's chromium: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    zenoh_ep = f"tcp/127.0.0.1:{_free_tcp()}"
    rows = []
    load0, steal0, t0 = os.getloadavg()[0], steal_s(), time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, \
            open_session(session_config("router", connect=(), listen=(zenoh_ep,))), sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            for n in args.vehicles:
                rows.append(measure(browser, zenoh_ep, n, args.seconds, Path(tmp), args.screenshots))
        finally:
            browser.close()
    wall = time.monotonic() - t0
    print(f"load average {load0:.2f} at the start, {os.getloadavg()[0]:.2f} at the end; "
          f"steal {1000 * (steal_s() - steal0) / wall:.0f} ms/s over {wall:.0f} s\n")
    print("| vehicles | events/s | frames/s | work mean ms | work p95 ms | work max ms "
          "| interval mean ms | interval p95 ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['n']} | {r['events_s']:.0f} | {r['fps']:.1f} | {r['work_mean']:.2f} "
              f"| {r['work_p95']:.2f} | {r['work_max']:.1f} | {r['int_mean']:.1f} | {r['int_p95']:.1f} |")


if __name__ == "__main__":
    main()
