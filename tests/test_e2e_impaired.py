"""A hot mission through the fault-injection relay, end to end over real processes.

``sitl-sim`` (three vehicles, one process) and ``gcs serve`` talk only through
``radswarm_tools.impair``: each vehicle's offboard link (sent to ``--base-port`` + K - 1,
the relay's listening port, forwarded to where ``gcs serve`` listens; the station's replies
come back the same way) loses 20 % of its datagrams and delays the rest 50 +- 20 ms, each
way; the Zenoh TCP of ``sitl-sim`` and of ``gcs serve`` (one relay link each, to the Zenoh
router this test opens) is delayed 50 +- 20 ms each way (the relay's TCP mode never loses
bytes: a lost chunk would cost a retransmission, not wanted here). The relay is seeded.

The source is four times the paper's (a = 6.8e4, as the hot demo test), so the decision
is near certain and comes early. The run is judged from what it produces: the in-test
router records every Zenoh sample (``zenoh.jsonl``), ``gcs serve --out`` writes the tlogs,
``gcs report`` makes ``summary.json``, whose closest approaches must respect the config's
d1 (between airborne vehicles) and d2 (vehicle to target) over the whole run; the
detection samples must end "radioactive"; the relay's own counters must show it dropped
about 20 % of every MAVLink link's datagrams in each direction and none of the Zenoh bytes.
The station's log says how many links it declared lost (printed; docs/benchmarks.md, "A
mission through the relay", has the grid and the closest approaches seen at each impairment).
"""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import free_port, stop_process, wait_for
from ports import free_base

from gcs.config import load_config
from gcs.report.load import on_sender_clock
from gcs.service.recorder import Recorder
from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, decode

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
N_VEHICLES = 3
SOURCE_A = 6.8e4  # source intensity of eq. (1): 4 x the paper's 1.7e4 (~20 uCi)
LOSS = 0.2  # probability a MAVLink datagram is dropped, each way
DELAY_S = 0.05  # one-way delay, every link, each way
JITTER_S = 0.02  # uniform +- around DELAY_S
RELAY_SEED = 11
# Each MAVLink link direction carries at least this many datagrams in a mission (about 1000
# one way: the mission's length moves it), and drops LOSS of them within 5 sigma of a binomial
# draw of that size, or 0.05, whichever is wider.
MIN_PACKETS = 400
STATS_PERIOD_S = 0.5  # the relay's counters are printed this often
DECISION_TIMEOUT_S = 60.0  # from the start of the processes to the decision
LANDED_TIMEOUT_S = 40.0  # from the decision to gcs serve's exit (the team home and landing)


class Relay:
    """``python -m radswarm_tools.impair`` with its JSON lines read on a thread."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "radswarm_tools.impair", *args],
                                     stdout=subprocess.PIPE, stderr=self._log, text=True)
        self.events: list[dict[str, Any]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        try:
            wait_for(lambda: self.events or self.proc.poll() is not None, 30, what="the relay's ready line")
        except BaseException:
            self.stop()
            raise
        if not self.events:
            self.stop()
            pytest.fail("the relay exited: " + log_path.read_text())
        self.ready = self.events[0]
        assert self.ready["event"] == "ready", self.ready

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.events.append(json.loads(line))

    def port(self, link: str) -> int:
        return int(self.ready["links"][link]["listen"].rsplit(":", 1)[1])

    def counters_at(self, t_monotonic: float) -> dict[str, Any] | None:
        """The last periodic counters (by link) printed at or before ``t_monotonic`` (time.monotonic)."""
        t0 = self.ready["t0_monotonic"]
        before = [e for e in list(self.events)
                  if e["event"] == "stats" and not e["final"] and t0 + e["t_s"] <= t_monotonic]
        return before[-1]["links"] if before else None

    def stop(self) -> dict[str, Any] | None:
        """SIGTERM; the final counters by link (None if the relay did not stop cleanly)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(10)
        self._log.close()
        final = self.events[-1] if self.events else {}
        return final["links"] if final.get("event") == "stats" and final.get("final") else None


def _two_port_blocks(n: int) -> tuple[int, int]:
    """Two disjoint blocks of ``n`` free UDP ports: where the relay listens, where gcs serve does."""
    a = free_base(n)
    while True:
        b = free_base(n)
        if abs(a - b) >= n:
            return a, b


def _config(tmp_path: Path, gcs_base: int, zenoh_ep: str) -> Path:
    """configs/sim.toml: links on ``gcs_base``.., Zenoh through the relay, the hot source."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    for k in range(N_VEHICLES):
        old = f"udpin:127.0.0.1:{14540 + k}"
        assert old in text
        text = text.replace(old, f"udpin:127.0.0.1:{gcs_base + k}")
    assert "tcp/127.0.0.1:7447" in text and "a = 1.7e4" in text
    text = text.replace("tcp/127.0.0.1:7447", zenoh_ep).replace("a = 1.7e4", f"a = {SOURCE_A:.1e}")
    # The window opens at the team's first tick, as DECISION_TIMEOUT_S was timed (not once the team
    # holds the formation it earned, some 10 s later).
    assert 'window_opens = "formation"' in text
    text = text.replace('window_opens = "formation"', 'window_opens = "team"')
    path = tmp_path / "impaired.toml"
    path.write_text(text)
    return path


def _scenario(tmp_path: Path) -> Path:
    """The relay's scenario: loss on the MAVLink links only (delay and jitter are every link's base)."""
    path = tmp_path / "impair.toml"
    path.write_text("".join(f'[[phase]]\nlink = "mav{k}"\nloss = {LOSS}\n\n'
                            for k in range(1, N_VEHICLES + 1)))
    return path


@pytest.mark.timeout(180)
def test_a_hot_mission_through_a_lossy_delayed_relay_keeps_d1_d2_and_decides(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    sitl_base, gcs_base = _two_port_blocks(N_VEHICLES)
    router_port = free_port(socket.SOCK_STREAM)
    router_ep = f"tcp/127.0.0.1:{router_port}"
    detections: list[Detection] = []
    lock = threading.Lock()

    def on_detection(sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), Detection)
        if not isinstance(d, DecodeError):
            with lock:
                detections.append(d)

    def last_detection() -> Detection | None:
        with lock:
            return detections[-1] if detections else None

    relay_args = ["--seed", str(RELAY_SEED), "--stats", str(STATS_PERIOD_S),
                  "--delay", str(DELAY_S), "--jitter", str(JITTER_S),
                  "--scenario", str(_scenario(tmp_path)),
                  "--tcp", f"zenoh_sitl=127.0.0.1:0,127.0.0.1:{router_port}",
                  "--tcp", f"zenoh_gcs=127.0.0.1:0,127.0.0.1:{router_port}"]
    for k in range(N_VEHICLES):
        relay_args += ["--udp", f"mav{k + 1}=127.0.0.1:{sitl_base + k},127.0.0.1:{gcs_base + k}"]

    procs: dict[str, subprocess.Popen[bytes]] = {}
    relay: Relay | None = None
    final: dict[str, Any] | None = None
    t_start = time.monotonic()
    with open_session(session_config("router", connect=(), listen=(router_ep,))) as router, \
            Recorder(router, "default", run_dir):
        router.declare_subscriber("radswarm/default/detection", on_detection)
        try:
            relay = Relay(relay_args, run_dir / "impair.log")
            config = _config(tmp_path, gcs_base, f"tcp/127.0.0.1:{relay.port('zenoh_gcs')}")
            cfg = load_config(config)
            with open(run_dir / "sitl-sim.log", "wb") as sitl_log, \
                    open(run_dir / "gcs-serve.log", "wb") as serve_log:
                procs["sitl"] = subprocess.Popen(
                    [str(BIN / "sitl-sim"), "--vehicles", str(N_VEHICLES), "--base-port", str(sitl_base),
                     "--gcs-port", str(free_port()), "--source-intensity", repr(SOURCE_A),
                     "--zenoh", f"tcp/127.0.0.1:{relay.port('zenoh_sitl')}"],
                    stdout=sitl_log, stderr=subprocess.STDOUT)
                procs["serve"] = subprocess.Popen(
                    [str(BIN / "gcs"), "serve", "--config", str(config), "--out", str(run_dir)],
                    stdout=serve_log, stderr=subprocess.STDOUT)

            def decided() -> bool:
                if procs["serve"].poll() is not None:
                    pytest.fail("gcs serve exited before deciding:\n"
                                + (run_dir / "gcs-serve.log").read_text()[-3000:])
                d = last_detection()
                return d is not None and d.decision != "pending"

            wait_for(decided, DECISION_TIMEOUT_S, interval=0.05, what="the decision")
            t_decided = time.monotonic()
            # on_decision = "land": gcs serve ends once every vehicle is home and landing.
            assert procs["serve"].wait(LANDED_TIMEOUT_S) == 0, (run_dir / "gcs-serve.log").read_text()[-3000:]
            t_landed = time.monotonic()
        finally:
            for p in procs.values():
                stop_process(p, 15.0)
            if relay is not None:
                final = relay.stop()

    print(f"wall time: decided {t_decided - t_start:.1f} s, gcs serve ended {t_landed - t_start:.1f} s "
          f"after the start")
    d = last_detection()
    assert d is not None and d.decision == "radioactive", d
    assert d.pfa_bound <= cfg.detection.alpha

    # The relay impaired: about LOSS of every MAVLink link's datagrams dropped, each way; the
    # Zenoh links carried both processes' sessions, delayed and never losing a byte (what the
    # relay still held for a connection when its end closed, at the processes' exit, it counts
    # as dropped: so the Zenoh links are judged by their counters at the decision).
    assert final is not None, "the relay gave no final counters"
    at_decision = relay.counters_at(t_decided) if relay is not None else None
    assert at_decision is not None, "the relay printed no counters before the decision"
    for k in range(1, N_VEHICLES + 1):
        for direction in ("a_to_b", "b_to_a"):
            c = final[f"mav{k}"][direction]
            assert c["packets_in"] >= MIN_PACKETS, (k, direction, c)
            fraction = c["dropped"] / c["packets_in"]
            band = max(0.05, 5.0 * math.sqrt(LOSS * (1.0 - LOSS) / c["packets_in"]))
            assert abs(fraction - LOSS) <= band, (k, direction, fraction, band, c)
            assert c["delayed"] == c["packets_in"] - c["dropped"], (k, direction, c)  # all of the rest
    for link in ("zenoh_sitl", "zenoh_gcs"):
        z = at_decision[link]
        assert z["connections"] >= 1, (link, z)
        for direction in ("a_to_b", "b_to_a"):
            c = z[direction]
            assert c["bytes_out"] > 0 and c["dropped"] == 0, (link, direction, z)
            assert c["delayed"] == c["packets_in"], (link, direction, z)  # every chunk
            assert final[link][direction]["retransmitted"] == 0, (link, direction, final[link])

    # The run's closest approaches, from its tlogs and Zenoh recording.
    report = subprocess.run([str(BIN / "gcs"), "report", str(run_dir), "--scenario", str(cfg.world.scenario),
                             "--d1", repr(cfg.safety.d1_m), "--d2", repr(cfg.safety.d2_m)],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stdout + report.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["decision"] == "radioactive", summary
    assert summary["n_vehicles"] == N_VEHICLES
    for sysid, v in summary["vehicles"].items():
        assert v["airborne_s"] > 5.0, (sysid, v)  # every vehicle flew: the minima cover the mission
    assert summary["min_inter_vehicle_m"] is not None and summary["min_vehicle_target_m"] is not None
    assert summary["min_inter_vehicle_m"] >= cfg.safety.d1_m, summary
    assert summary["min_vehicle_target_m"] >= cfg.safety.d2_m, summary
    serve_text = (run_dir / "gcs-serve.log").read_text()
    print(f"min inter-vehicle {summary['min_inter_vehicle_m']:.3f} m (d1 {cfg.safety.d1_m} m), "
          f"min vehicle-target {summary['min_vehicle_target_m']:.3f} m (d2 {cfg.safety.d2_m} m), "
          f"decided at {d.decided_at_s} s of the window, link losses logged {serve_text.count('link lost')}")


def test_the_report_pairs_positions_by_their_senders_clock_not_their_jittered_receive_times() -> None:
    """What the mission above is judged by: positions 20 ms apart that arrive 50 +- 20 ms late (and
    in a burst after a 0.5 s stall of the receiver) are paired by when they were sent."""
    rng = np.random.default_rng(3)
    sent_s = np.arange(0.0, 20.0, 0.02)  # 50 Hz, the sender's clock
    speed_m_s, gap_m, boot_unix_s = 1.5, 1.6, 1.8e9
    # Two vehicles in a line at 1.5 m/s, the follower gap_m behind: any misplacement in time of a
    # sample shows as a distance other than gap_m.
    lead_x_m, follow_x_m = speed_m_s * sent_s + gap_m, speed_m_s * sent_s
    times = []
    for _ in range(2):
        recv_s = boot_unix_s + sent_s + DELAY_S + rng.uniform(-JITTER_S, JITTER_S, sent_s.size)
        recv_s[(sent_s >= 5.0) & (sent_s < 5.5)] = boot_unix_s + 5.5 + DELAY_S  # a stall: one burst
        order = np.argsort(recv_s, kind="stable")  # as received: jitter reorders them
        t = np.empty_like(sent_s)
        t[order] = on_sender_clock(recv_s[order], sent_s[order])
        times.append((recv_s, t))
    grid = np.arange(boot_unix_s + 1.0, boot_unix_s + 19.0, 0.02)

    def closest_m(t_lead: np.ndarray, t_follow: np.ndarray) -> float:
        o1, o2 = np.argsort(t_lead, kind="stable"), np.argsort(t_follow, kind="stable")
        lead = np.interp(grid, t_lead[o1], lead_x_m[o1])
        return float(np.min(lead - np.interp(grid, t_follow[o2], follow_x_m[o2])))

    (recv_lead, t_lead), (recv_follow, t_follow) = times
    assert np.all(np.abs(t_lead - (boot_unix_s + sent_s + DELAY_S)) < 0.005)
    assert closest_m(t_lead, t_follow) == pytest.approx(gap_m, abs=0.01)
    assert closest_m(recv_lead, recv_follow) < gap_m - 0.03  # receive times alone: centimetres short
    # A sender whose clock starts again (a reboot) gets a delay of its own; one whose clock does
    # not run keeps its receive times.
    recv_s = boot_unix_s + np.arange(0.0, 10.0, 0.02) + DELAY_S
    rebooted = np.where(np.arange(recv_s.size) < 250, np.arange(recv_s.size) * 0.02 + 100.0,
                        (np.arange(recv_s.size) - 250) * 0.02)
    assert np.allclose(on_sender_clock(recv_s, rebooted), recv_s)
    assert np.array_equal(on_sender_clock(recv_s, np.zeros_like(recv_s)), recv_s)
