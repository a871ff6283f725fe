"""The dashboard page in real headless Chromium (Playwright), on a real mission feed and a replay.

The feed is a lockstep mission (``gcs.lockstep.run_lockstep``: the real ground-station loop body
flying the simulated team against a hot source), paced to twice real time, its station's output
published on a real Zenoh router as ``gcs serve`` publishes it; the real ``gcs dashboard`` serves
the page from that router, and a ``Recorder`` on the router writes the run's ``zenoh.jsonl`` for
the replay. The browser is Debian's ``chromium`` (Playwright's own download cannot work offline):
without it or without Playwright the tests skip saying how to install them, and fail under
``CI=true``.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import free_port, stop_process, wait_for

from gcs.config import DeploymentConfig, load_config
from gcs.core.station import GroundStation, StationStep
from gcs.lockstep import run_lockstep
from gcs.service.recorder import Recorder
from protocol.session import open_session, session_config
from protocol.topics import Detection, FleetKeys, TargetTrack, VehicleState, encode

ROOT = Path(__file__).resolve().parent.parent
GCS = str(Path(sys.executable).with_name("gcs"))
JSON = zenoh.Encoding.APPLICATION_JSON
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
PACE = 2.0  # simulated seconds per wall-clock second
STATE_EVERY = 10  # ticks of the 100 Hz loop per published state: 10 Hz, as gcs serve


def chromium_path() -> str | None:
    """Debian's chromium (``RADSWARM_CHROMIUM`` overrides), or None if it is not an executable."""
    exe = os.environ.get("RADSWARM_CHROMIUM") or shutil.which("chromium")
    return exe if exe is not None and os.access(exe, os.X_OK) else None


def require_browser() -> str:
    """The chromium to launch; skip (fail under ``CI=true``) saying how to install what is missing."""
    missing = []
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("Playwright for Python (pip install -e '.[test]')")
    exe = chromium_path()
    if exe is None:
        missing.append("Debian's chromium (apt-get install -y chromium; make test does it as root)")
    if missing:
        msg = "the page tests need " + " and ".join(missing)
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    assert exe is not None
    return exe


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    exe = require_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def hot_config(tmp: Path) -> Path:
    """configs/sim.toml with a four times stronger source, as tests/test_e2e_demo.py (a sure decision)."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    assert "a = 1.7e4" in text
    path = tmp / "config.toml"
    path.write_text(text.replace("a = 1.7e4", "a = 6.8e4"))
    return path


class _Done(Exception):  # noqa: N818 - not an error: the end of a run
    """Ends a lockstep run from inside its loop."""


class PublishingStation(GroundStation):
    """The ground station of a lockstep run, publishing what ``gcs serve`` publishes, paced.

    The run ends (``_Done`` out of the loop) ``after_decision_s`` simulated seconds after the
    decision, so that the page shows the decided state for a while.
    """

    def __init__(self, cfg: DeploymentConfig, session: zenoh.Session, pace: float | None,
                 after_decision_s: float = 3.0) -> None:
        super().__init__(cfg.station)
        self.after_decision_s = after_decision_s
        self.decided_t: float | None = None
        self.keys = FleetKeys(cfg.fleet)
        self.session = session
        self.pace = pace
        self.ticks = 0
        self.wall0: float | None = None
        self.seen: dict[int, tuple[Sequence[float], Sequence[float]]] = {}
        self.track: TargetTrack | None = None
        self.yaw: dict[int, float] = {}
        self.decision = "pending"

    def observe_target(self, track: TargetTrack) -> None:
        self.track = track
        super().observe_target(track)

    def observe_vehicle(self, sysid: int, t: float, pos_enu: Sequence[float],
                        vel_enu: Sequence[float]) -> None:
        self.seen[sysid] = (pos_enu, vel_enu)
        super().observe_vehicle(sysid, t, pos_enu, vel_enu)

    def step(self, t: float, dt: float, streaming: Sequence[int], active: Sequence[int]) -> StationStep:
        out = super().step(t, dt, streaming, active)
        for s, sp in out.setpoints.items():
            self.yaw[s] = float(sp.yaw_enu)
        self.ticks += 1
        if self.ticks % STATE_EVERY == 0:
            self._publish(t, out, bool(active))
        if out.detection.decision != "pending" and self.decided_t is None:
            self.decided_t = t
        if self.decided_t is not None and t > self.decided_t + self.after_decision_s:
            raise _Done
        return out

    def _publish(self, t: float, out: StationStep, active: bool) -> None:
        if self.pace is not None:
            if self.wall0 is None:
                self.wall0 = time.monotonic() - t / self.pace
            # The feed's own rate: the lockstep loop runs far faster than real time.
            ahead = self.wall0 + t / self.pace - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
        put = self.session.put
        for s, (pos, vel) in self.seen.items():
            goal = out.goals.get(s)
            state = VehicleState(
                t=t, sysid=s, pos_enu=tuple(map(float, pos)), vel_enu=tuple(map(float, vel)),
                yaw_enu=self.yaw.get(s, 0.0), armed=True, mode="OFFBOARD" if active else "AUTO.TAKEOFF",
                link_up=True, in_formation=bool(out.in_formation.get(s, False)),
                goal_enu=None if goal is None else tuple(map(float, goal)), phi=out.phi.get(s))
            put(self.keys.state(s), encode(state), encoding=JSON)
        if self.track is not None:
            put(self.keys.target_track, encode(self.track), encoding=JSON)
        if out.formation is not None:
            put(self.keys.formation, encode(out.formation), encoding=JSON)
        det: Detection = out.detection
        put(self.keys.detection, encode(det), encoding=JSON)
        self.decision = det.decision


def fly(cfg: DeploymentConfig, connect: str, pace: float | None) -> str:
    """One lockstep mission published through the router at ``connect``, to its decision and on."""
    with open_session(session_config("client", connect=(connect,))) as session:
        token = session.liveliness().declare_token(FleetKeys(cfg.fleet).alive("gcs"))
        station = PublishingStation(cfg, session, pace)
        with contextlib.suppress(_Done):
            run_lockstep(cfg, station=station, hot=True, seed=0, stop_at_decision=False, max_time_s=40.0)
        token.undeclare()
    return station.decision


class Flight(threading.Thread):
    """``fly`` in a thread; ``decision`` once it ended, ``error`` if it raised."""

    def __init__(self, cfg: DeploymentConfig, connect: str, pace: float | None) -> None:
        super().__init__(daemon=True)
        self.args = (cfg, connect, pace)
        self.decision: str | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.decision = fly(*self.args)
        except BaseException as exc:  # reported by the test that joins
            self.error = exc


def start_dashboard(args: list[str], port: int, log: Path) -> subprocess.Popen[bytes]:
    """The real ``gcs dashboard ARGS`` on ``port``, once it serves the page."""
    proc = subprocess.Popen([GCS, "dashboard", *args, "--dashboard", f"127.0.0.1:{port}"],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)

    def up() -> bool:
        assert proc.poll() is None, log.read_text()
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return True
        except OSError:
            return False

    wait_for(up, 15.0, 0.05, "gcs dashboard to listen")
    return proc


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the live test records its mission; the replay test records one itself if it is run alone."""
    d = tmp_path_factory.mktemp("page-run")
    hot_config(d)
    return d


def wait_js(page: Any, expr: str, timeout_s: float, what: str, arg: Any = None) -> Any:
    """``page.wait_for_function`` with a readable failure naming ``what``."""
    from playwright.sync_api import TimeoutError as PwTimeout

    try:
        return page.wait_for_function(expr, arg=arg, timeout=timeout_s * 1000, polling=100).json_value()
    except PwTimeout:
        state = page.evaluate("""() => { const d = window.dashboard; if (!d) return 'no window.dashboard';
            return {vehicles: [...d.model.vehicles.keys()], markers: d.markers, events: d.model.events,
                    banner: document.getElementById('banner').textContent,
                    status: document.getElementById('status').textContent}; }""")
        pytest.fail(f"timed out after {timeout_s} s waiting for {what}; page: {state}")


MARKERS = """() => { const d = window.dashboard;
    return d && Object.keys(d.markers).length >= 3 ? d.markers : null; }"""
MOVED = """(start) => { const m = window.dashboard.markers;
    return Object.keys(start).every((s) => m[s]
        && Math.hypot(m[s][0] - start[s][0], m[s][1] - start[s][1]) > 15); }"""
LIVE = "() => window.dashboard && document.getElementById('status').dataset.state === 'live'"
DECIDED = "() => document.getElementById('banner').dataset.decision === 'radioactive'"
HISTORY = """() => window.dashboard.model.history.map((p) => [p.e, p.s, p.j])"""


def test_live_mission_on_the_page(browser: Any, run_dir: Path, tmp_path: Path) -> None:
    cfg = load_config(run_dir / "config.toml")
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    port = free_port(socket.SOCK_STREAM)
    with open_session(session_config("router", connect=(), listen=(ep,))) as router, \
            Recorder(router, cfg.fleet, run_dir):
        proc = start_dashboard(["--config", str(run_dir / "config.toml"), "--connect", ep], port,
                               tmp_path / "dashboard.log")
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        flight: Flight | None = None
        try:
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"http://127.0.0.1:{port}/")
            wait_js(page, LIVE, 15.0, "the page's event stream to open")
            flight = Flight(cfg, ep, PACE)
            flight.start()
            start = wait_js(page, MARKERS, 30.0, "a marker for each of the 3 vehicles")
            assert sorted(map(int, start)) == cfg.sysids
            wait_js(page, MOVED, 30.0, "every vehicle's marker to move", arg=start)
            wait_js(page, DECIDED, 60.0, "the decision banner")
            banner = page.inner_text("#banner")
            assert banner.startswith("RADIOACTIVE — PFA ≤ 1.0e-3"), banner
            hist = page.evaluate(HISTORY)
            stats = [s for _, s, _ in hist]
            # The window opens once the team holds its formation, and this source is decided on
            # a couple of seconds later: some 10 samples at the payload's 10 Hz.
            assert len(hist) >= 5 and max(stats) > stats[0] + 5.0, (len(hist), stats[:5])
            # The sequential rule decided while the deadline test had no finite threshold: the page
            # holds null (a shaded stretch), never a number standing in for it.
            assert all(j is None or math.isfinite(j) for _, _, j in hist)
            rows = page.eval_on_selector_all("#vehicles tr", "rs => rs.map(r => r.dataset.sysid)")
            assert rows == [str(s) for s in cfg.sysids]
            assert page.eval_on_selector("#numbers", "el => el.textContent").count("PFA bound") == 1
            page.screenshot(path=str(tmp_path / "dashboard.png"))
            flight.join(30.0)
            assert flight.error is None, flight.error
            assert flight.decision == "radioactive"
            assert not errors, errors
        finally:
            page.close()
            stop_process(proc, 10.0)
            if flight is not None:
                flight.join(30.0)


def test_replay_reaches_the_same_decision(browser: Any, run_dir: Path, tmp_path: Path) -> None:
    if not (run_dir / "zenoh.jsonl").exists():  # run alone: record a mission at full speed
        cfg = load_config(run_dir / "config.toml")
        ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        with open_session(session_config("router", connect=(), listen=(ep,))) as router, \
                Recorder(router, cfg.fleet, run_dir) as rec:
            assert fly(cfg, ep, pace=4.0) == "radioactive"
            wait_for(lambda: rec.stats.samples > 0, 5.0, 0.05, "the recording")
    port = free_port(socket.SOCK_STREAM)
    proc = start_dashboard(["--replay", str(run_dir), "--speed", "5"], port, tmp_path / "replay.log")
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(f"http://127.0.0.1:{port}/")
        wait_js(page, "() => window.dashboard && window.dashboard.replay !== null && "
                "!document.getElementById('replay').hidden", 15.0, "the replay controls")
        wait_js(page, MARKERS, 30.0, "the replayed vehicles' markers")
        wait_js(page, DECIDED, 60.0, "the replayed decision banner")
        assert page.inner_text("#banner").startswith("RADIOACTIVE — PFA ≤ 1.0e-3")
        duration = page.evaluate("() => window.dashboard.replay.duration")
        assert duration > 3.0
        # Seek back to the start: the page starts again from there, pending, and decides again.
        page.eval_on_selector("#seek", "(el) => { el.value = '0.5'; el.dispatchEvent(new Event('change')); }")
        wait_js(page, "() => document.getElementById('banner').dataset.decision !== 'radioactive'", 10.0,
                "the banner to leave the decision after seeking to the start")
        wait_js(page, DECIDED, 60.0, "the decision again after the seek")
        page.screenshot(path=str(tmp_path / "replay.png"))
        assert not errors, errors
    finally:
        page.close()
        stop_process(proc, 10.0)
