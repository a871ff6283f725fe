"""End to end over real processes, UDP and Zenoh: ``gcs demo`` hot and cold.

Each test runs the real ``gcs demo`` (which opens the Zenoh router and starts
``sitl-sim`` and ``gcs serve`` as processes) and judges the run from what it
wrote (``summary.json``) and from a plain Zenoh client that imports nothing of
radswarm. The cold mission flies through hostile MAVLink traffic (10^4 bad datagrams
and a stranger, on every link of both sides) and is judged by the links' counters
too (``link-stats`` in the processes' logs) and the vehicles' tlogs.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
import select
import selectors
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
from conftest import free_port, wait_for
from ports import free_base
from pymavlink import mavutil

from gcs.cli.plan import resolve_inputs
from gcs.config import load_config
from gcs.core.plan import make_plan
from gcs.service.demo import stop_process
from protocol.mavlink import mavlink, parse_endpoint

ROOT = Path(__file__).resolve().parent.parent
GCS = str(Path(sys.executable).with_name("gcs"))

PLAIN_CLIENT = textwrap.dedent(
    """
    # A dashboard's view: only zenoh and json, no radswarm import.
    import json, sys, time, zenoh
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/timeout_ms", "-1")  # wait for the router: the demo opens it
    cfg.insert_json5("connect/exit_on_failure", "false")
    seen = {}
    bad = []
    def on_sample(sample):
        key = str(sample.key_expr)
        try:
            payload = json.loads(sample.payload.to_bytes())
            assert isinstance(payload, dict) and payload["v"] == 1
        except Exception as exc:
            bad.append(f"{key}: {exc}")
            return
        seen[key] = payload
    def on_alive(sample):
        seen.setdefault(str(sample.key_expr), {"alive": str(sample.kind)})
    print("ready", flush=True)
    with zenoh.open(cfg) as s:
        s.declare_subscriber("radswarm/default/**", on_sample)
        # history: tokens declared before this subscriber (gcs serve may be up first) count too
        s.liveliness().declare_subscriber("radswarm/default/alive/**", on_alive, history=True)
        deadline = time.monotonic() + float(sys.argv[1])
        while time.monotonic() < deadline:
            det = seen.get("radswarm/default/detection")
            if det and det.get("decision") != "pending" and len(seen) >= 9:
                break
            time.sleep(0.2)
    print(json.dumps({"keys": sorted(seen), "bad": bad,
                      "detection": seen.get("radswarm/default/detection"),
                      "states": {k: v for k, v in seen.items() if k.endswith("/state")}}), flush=True)
    """
)


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def _config_on_free_ports(tmp_path: Path) -> tuple[Path, int]:
    """configs/sim.toml with its Zenoh router and vehicle links moved to free ports."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    base = free_base(3)
    for k in range(3):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    zport = free_port(socket.SOCK_STREAM)
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{zport}")
    path = tmp_path / "sim.toml"
    path.write_text(text)
    return path, zport


def _hot_config(tmp_path: Path) -> Path:
    """configs/sim.toml with a four times stronger source (a = 6.8e4, ~20 uCi).

    With the paper's 5 uCi the top detector sees ~0.12 counts/s: over a 50 s window the
    decision needs about four counts, and a hot target is missed roughly one run in three
    (the Chernoff PMD bound is 0.52). A test must not depend on that coin; the stronger
    source makes the hot decision near certain, and everything else stays the paper's.
    """
    text = (ROOT / "configs" / "sim.toml").read_text()
    assert "a = 1.7e4" in text
    path = tmp_path / "hot.toml"
    path.write_text(text.replace("a = 1.7e4", "a = 6.8e4"))
    return path


def _plan_pmd(config: Path, d1_m: float, d2_m: float) -> float:
    """The QP bound ``gcs plan`` gives for ``config``, at separations ``d1_m`` and ``d2_m``."""
    inputs = dataclasses.replace(resolve_inputs(config, None, None, None), d1_m=d1_m, d2_m=d2_m)
    return float(make_plan(inputs, starts=1).qp.pmd_bound)


def _check_safety(summary: dict, d1: float, d2: float) -> None:
    assert summary["min_vehicle_target_m"] >= d2, summary
    assert summary["min_inter_vehicle_m"] >= d1, summary


@pytest.mark.timeout(300)
def test_hot_demo_decides_radioactive_and_a_plain_client_decodes_every_key(tmp_path: Path) -> None:
    if not _port_free(7447):
        pytest.fail("tcp/127.0.0.1:7447 is taken: the demo's default router endpoint must be free")
    out_dir = tmp_path / "run"
    config = _hot_config(tmp_path)
    client = subprocess.Popen([sys.executable, "-c", PLAIN_CLIENT, "200"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert client.stdout is not None and client.stdout.readline().strip() == "ready"
        # The dashboard on a free port: demos side by side (or a dashboard already open) never share 7480.
        dash_port = free_port(socket.SOCK_STREAM)
        demo = subprocess.run([GCS, "demo", "--config", str(config), "--out", str(out_dir),
                               "--dashboard", f"127.0.0.1:{dash_port}"],
                              capture_output=True, text=True, timeout=240)
        seen_text, client_err = client.communicate(timeout=60)
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert re.search(r"decided: target is RADIOACTIVE at t = [\d.]+ s", demo.stdout), demo.stdout
    assert f"dashboard: http://127.0.0.1:{dash_port}/\n" in demo.stdout, demo.stdout

    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["v"] == 1 and summary["radioactive"] is True
    assert summary["pfa_bound"] <= 1e-3
    cfg = load_config(config)
    _check_safety(summary, cfg.safety.d1_m, cfg.safety.d2_m)
    # The flown formation is the plan's optimum at the separations it was designed at (d1, d2 plus
    # the margins the team earned: less than gcs plan's fixed margin), up to the obstacle rows
    # active where the target was at the decision (a networked run decides at a slightly
    # different place each time).
    d1_f, d2_f = summary["formation_d1_m"], summary["formation_d2_m"]
    assert cfg.safety.d1_m < d1_f <= cfg.safety.formation_d1_m, summary
    assert cfg.safety.d2_m < d2_f <= cfg.safety.formation_d2_m, summary
    ratio = summary["formation_pmd_bound"] / _plan_pmd(config, d1_f, d2_f)
    assert 0.99 <= ratio <= 1.1, ratio
    for name in ("vehicle-1.tlog", "vehicle-2.tlog", "vehicle-3.tlog", "zenoh.jsonl", "report.html",
                 "top_view.png", "inter_vehicle.png", "vehicle_target.png", "navigation.png",
                 "detection.png"):
        assert (out_dir / name).stat().st_size > 0, name

    # gcs report re-renders the run from its tlogs and recorded samples alone.
    (out_dir / "top_view.png").unlink()
    again = subprocess.run([GCS, "report", str(out_dir)], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert (out_dir / "top_view.png").stat().st_size > 0
    rerendered = json.loads((out_dir / "summary.json").read_text())
    assert rerendered["radioactive"] is True
    assert rerendered["min_inter_vehicle_m"] == pytest.approx(summary["min_inter_vehicle_m"])
    bad = subprocess.run([GCS, "report", str(tmp_path / "no-such-run")], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "no-such-run" in bad.stderr

    seen = json.loads(seen_text.strip().splitlines()[-1])
    assert seen["bad"] == [], seen["bad"]
    expected = {"radswarm/default/target/track", "radswarm/default/formation",
                "radswarm/default/detection", "radswarm/default/alive/gcs"}
    for sysid in (1, 2, 3):
        expected |= {f"radswarm/default/vehicle/{sysid}/counts", f"radswarm/default/vehicle/{sysid}/state"}
    assert expected <= set(seen["keys"]), (expected - set(seen["keys"]), client_err)
    assert seen["detection"]["decision"] == "radioactive"
    # Each vehicle flew under the station's set-points, and its state says how fresh they are.
    for sysid in (1, 2, 3):
        age = seen["states"][f"radswarm/default/vehicle/{sysid}/state"]["setpoint_age_s"]
        assert isinstance(age, float) and age >= 0.0, (sysid, age)


# ------------------------------------------------------------ the cold mission, under garbage

GARBAGE_DATAGRAMS = 10_000
"""Bad datagrams sent during the cold mission, to the station's udpin ports and the vehicles' ports."""
GARBAGE_SPREAD_S = 15.0
"""How long they are spread over, from the moment every link is pinned on both sides: inside the
flight (the 20 s window opens once the team is in formation, a few seconds later), so all of it
reaches sockets that are still read."""
STRANGER_ROUNDS = 5
"""Times the stranger speaks to every port, from the first to the last moment of the garbage."""
FOREIGN_SYSID = 200
"""A system outside the team: the valid frames of a "wrong sysid" come from it."""
PREPIN_MAX = 400
"""At most this many of the vehicle's own datagrams count as a stranger's at the station, before its
first heartbeat pins the link: telemetry is ~100 datagrams/s and the heartbeat 1 Hz."""
LOOPBACK = "127.0.0.1"
_FRAMER = ("garbage", "truncated", "bad_crc", "unknown_id", "malformed")
"""The framer's drop reasons each bad datagram is labelled with (``protocol.mavlink.FrameStats``)."""
_PIN_GCS = re.compile(r"vehicle (\d+): answering 127\.0\.0\.1:(\d+)")
_PIN_SITL = re.compile(r"sysid (\d+) offboard: pinned to 127\.0\.0\.1:(\d+)")


class _Item(NamedTuple):
    """One datagram of the hostile traffic."""

    at_s: float   # when, from the start of the garbage
    via: str      # "plain" (the garbage sender's socket), "spoofed" (from the port's peer) or "stranger"
    target: int   # index into the targets: the station's ports by sysid, then the vehicles'
    label: str    # what a link that parses it counts: a _FRAMER reason, "wrong_sysid" or "heartbeat"
    data: bytes


def _bad_datagrams(rng: np.random.Generator, n: int) -> list[tuple[str, bytes]]:
    """``n`` bad datagrams, each labelled with what a link that parses it counts.

    Random bytes, empty and 1-byte datagrams, truncated frames, frames announcing more than they
    hold, bad CRCs, unknown message ids, unknown incompatibility flags, and valid frames of a system
    outside the team (``wrong_sysid``); every frame packed by a packer of its own.
    """
    foreign = mavlink.MAVLink(None, srcSystem=FOREIGN_SYSID, srcComponent=1)
    samples = [bytes(m.pack(foreign)) for m in (
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                          mavlink.MAV_STATE_STANDBY, 3),
        mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0),
        mavlink.MAVLink_attitude_quaternion_message(1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))]

    def sample() -> bytearray:
        return bytearray(samples[int(rng.integers(0, len(samples)))])

    def noise() -> bytes:
        return rng.bytes(int(rng.integers(1, 80))).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x01")

    def one_byte() -> tuple[str, bytes]:
        if rng.random() < 0.5:
            return "truncated", b"\xfd"   # a marker: a stream parser would wait for the rest
        return "garbage", noise()[:1]

    def truncated() -> bytes:
        whole = sample()
        return bytes(whole[: int(rng.integers(1, len(whole)))])

    def long_start() -> bytes:
        # A frame announcing 255 payload bytes: a stream parser would swallow the next frames.
        return bytes((mavlink.PROTOCOL_MARKER_V2, 255, 0)) + rng.bytes(int(rng.integers(0, 120)))

    def bad_crc() -> bytes:
        b = sample()
        b[-1 - int(rng.integers(0, 2))] ^= 1 << int(rng.integers(0, 8))
        return bytes(b)

    def unknown_id() -> bytes:
        b = sample()
        msgid = int(rng.integers(50_000, 1 << 24))
        while msgid in mavlink.mavlink_map:
            msgid += 1
        b[7:10] = msgid.to_bytes(3, "little")
        return bytes(b)

    def malformed() -> bytes:
        b = sample()
        b[2] = 0x02   # an incompatibility flag no MAVLink 2 parser knows
        return bytes(b)

    kinds: list[Callable[[], tuple[str, bytes]]] = [
        lambda: ("garbage", noise()), lambda: ("garbage", b""), one_byte,
        lambda: ("truncated", truncated()), lambda: ("truncated", long_start()),
        lambda: ("bad_crc", bad_crc()), lambda: ("unknown_id", unknown_id()),
        lambda: ("malformed", malformed()), lambda: ("wrong_sysid", bytes(sample())),
    ]
    return [kinds[int(rng.integers(0, len(kinds)))]() for _ in range(n)]


def _plan(rng: np.random.Generator, sysids: list[int], spoof: bool) -> list[_Item]:
    """The hostile traffic in the order it is sent: the garbage, and the stranger's rounds.

    Each bad datagram goes to one of the 2N ports at random, from the garbage sender's own address
    or, with ``spoof``, half of them from the address of the peer that port is pinned to (so that
    it reaches the link's framer between genuine frames). The stranger, in each round, sends every
    port a valid HEARTBEAT (the vehicle's own autopilot's to the station, a ground station's to the
    vehicle: the heartbeat that pins a link there) and a 1-byte datagram.
    """
    n_targets = 2 * len(sysids)
    bad = _bad_datagrams(rng, GARBAGE_DATAGRAMS)
    dt = GARBAGE_SPREAD_S / len(bad)
    items = [_Item(i * dt, "spoofed" if spoof and rng.random() < 0.5 else "plain",
                   int(rng.integers(0, n_targets)), label, data) for i, (label, data) in enumerate(bad)]
    gcs_heartbeat = bytes(mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(
            mavlink.MAVLink(None, 255, 190)))
    for r in range(STRANGER_ROUNDS):
        at = r * GARBAGE_SPREAD_S / (STRANGER_ROUNDS - 1)
        for t in range(n_targets):
            if t < len(sysids):
                hb = bytes(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY,
                    3).pack(mavlink.MAVLink(None, sysids[t], 1)))
            else:
                hb = gcs_heartbeat
            items += [_Item(at, "stranger", t, "heartbeat", hb),
                      _Item(at, "stranger", t, "truncated", b"\xfd")]
    return sorted(items, key=lambda it: it.at_s)


def _spoofed(src: tuple[str, int], dst: tuple[str, int], payload: bytes) -> bytes:
    """An IPv4 UDP packet from ``src`` to ``dst``, for a raw socket (the kernel fills the IP checksum)."""
    udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0) + payload
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0x4000, 64, socket.IPPROTO_UDP, 0,
                     socket.inet_aton(src[0]), socket.inet_aton(dst[0]))
    return ip + udp


def _send(sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
    """``sendto`` on a non-blocking socket (the listener reads it), waiting for room if need be."""
    while True:
        try:
            sock.sendto(data, addr)
            return
        except BlockingIOError:
            select.select([], [sock], [], 1.0)


def _raw_socket() -> socket.socket | None:
    """A raw IPv4 socket (CAP_NET_RAW), or None where it is refused."""
    try:
        return socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    except OSError:
        return None


class _Listener:
    """Counts every byte that comes back to the garbage sender's and the stranger's sockets."""

    def __init__(self, socks: dict[str, socket.socket]) -> None:
        self.received = dict.fromkeys(socks, 0)
        self.sources: set[tuple[str, int]] = set()
        self._sel = selectors.DefaultSelector()
        for name, sock in socks.items():
            sock.setblocking(False)
            self._sel.register(sock, selectors.EVENT_READ, name)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(0.1):
                try:
                    data, addr = key.fileobj.recvfrom(65535)  # type: ignore[union-attr]
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError as exc:   # an ICMP error for what was sent: nothing came back
                    self.sources.add(("icmp", exc.errno or 0))
                    continue
                self.received[key.data] += len(data)
                self.sources.add(addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._sel.close()


def _text(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def _link_stats(text: str) -> list[dict[str, Any]]:
    return [json.loads(m) for m in re.findall(r"link-stats (\{.*\})", text)]


def _tlog_frames(path: Path) -> list[tuple[int, int]]:
    """(sysid, sequence number) of every frame a tlog holds, in order."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    try:
        while (m := log.recv_match()) is not None:
            assert m.get_type() != "BAD_DATA", m
            out.append((m.get_srcSystem(), m.get_seq()))
    finally:
        log.close()
    return out


@pytest.mark.timeout(300)
def test_cold_demo_through_garbage_and_a_stranger_loses_no_frame_answers_nothing_and_says_what_it_knows(
        tmp_path: Path) -> None:
    """The cold mission, a real ``gcs serve`` against a real ``sitl-sim``, under hostile traffic.

    10^4 bad datagrams spread over the flight to the station's udpin ports and the vehicles' own
    ports, half of them (given CAP_NET_RAW) from the address the port is pinned to, so they reach
    its framer between genuine frames, the other half from another address; and a stranger that
    speaks to every port. Nothing is lost: each vehicle's frames in its tlog have no gap in their
    sequence numbers, and every frame the station sent a vehicle (its ``sent``) was decoded there
    (``sitl-sim``'s ``messages``, less the valid frames of ours). Every bad datagram is counted by its
    reason, up to what the kernel dropped; no link is lost, no traceback is written, the stranger
    gets not one byte back, and the mission decides as it does without any of it.

    What it decides is honest: a 20 s window at the paper's source strength holds too little
    information to clear the target (the static plan needs about 24 s to have any finite
    threshold), so the deadline decision is "inconclusive", never "not radioactive" with a PMD
    bound of 1; the payload's threshold is null while the test has none, never 1e300, and no
    number in the log is printed to 300 digits.
    """
    config, _ = _config_on_free_ports(tmp_path)
    # A cold run decides at the deadline: a shorter window keeps the suite short, and the
    # decision rule is the same at any T.
    text = config.read_text()
    assert "deadline_s = 50.0" in text
    config.write_text(text.replace("deadline_s = 50.0", "deadline_s = 20.0"))
    cfg = load_config(config)
    sysids = cfg.sysids
    udpin = {v.sysid: parse_endpoint(v.endpoint).port for v in cfg.vehicles}
    raw = _raw_socket()
    if raw is None:
        warnings.warn("no CAP_NET_RAW: all the garbage comes from a stranger's address, none reaches a "
                      "link's framer between genuine frames", stacklevel=1)
    plan = _plan(np.random.default_rng(20260614), sysids, spoof=raw is not None)
    plain, stranger = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for sock in (plain, stranger):
        sock.bind((LOOPBACK, 0))
    listener = _Listener({"garbage sender": plain, "stranger": stranger})

    out_dir = tmp_path / "run"
    out_path, err_path = tmp_path / "demo.out", tmp_path / "demo.err"
    demo: subprocess.Popen[bytes] | None = None
    try:
        with open(out_path, "wb") as out, open(err_path, "wb") as err:
            demo = subprocess.Popen([GCS, "demo", "--cold", "--config", str(config), "--out", str(out_dir),
                                     "--dashboard", "off"], stdout=out, stderr=err)

        def pinned() -> dict[int, int] | None:
            """The vehicles' offboard ports once every link is pinned on both sides, else None."""
            assert demo is not None
            if demo.poll() is not None:
                pytest.fail(f"gcs demo exited with {demo.returncode}: {_text(out_path)}{_text(err_path)}")
            ports = {int(k): int(p) for k, p in _PIN_GCS.findall(_text(out_dir / "gcs-serve.log"))}
            sitl = {int(k): int(p) for k, p in _PIN_SITL.findall(_text(out_dir / "sitl-sim.log"))}
            return ports if all(k in ports and sitl.get(k) == udpin[k] for k in sysids) else None

        vehicle_port = wait_for(pinned, 150, interval=0.1,
                                what="every link pinned, at the station and at the vehicle")
        assert isinstance(vehicle_port, dict)
        targets = [(LOOPBACK, udpin[k]) for k in sysids] + [(LOOPBACK, vehicle_port[k]) for k in sysids]
        peers = [(LOOPBACK, vehicle_port[k]) for k in sysids] + [(LOOPBACK, udpin[k]) for k in sysids]

        # The garbage, paced by the clock (load, not synchronisation).
        t0 = time.monotonic()
        for item in plan:
            wait = t0 + item.at_s - time.monotonic()
            if wait > 0.001:
                time.sleep(wait)
            if item.via == "spoofed":
                assert raw is not None
                dst = targets[item.target]
                raw.sendto(_spoofed(peers[item.target], dst, item.data), dst)
            else:
                _send(stranger if item.via == "stranger" else plain, item.data, targets[item.target])
        spread_s = time.monotonic() - t0
        gcs_log = _text(out_dir / "gcs-serve.log")
        assert demo.poll() is None and "DECISION" not in gcs_log and "link-stats" not in gcs_log, \
            "the garbage must end inside the flight, while every link is read"
        demo.wait(timeout=240)
    finally:
        if demo is not None:
            stop_process(demo)
        listener.close()
        for sock in (plain, stranger, raw):
            if sock is not None:
                sock.close()
    # A stranger gets nothing back: not one byte to the stranger, nor to the garbage sender.
    assert listener.received == {"garbage sender": 0, "stranger": 0}, listener.sources
    # No traceback anywhere.
    demo_out, demo_err = _text(out_path), _text(err_path)
    for name, text in [("stdout", demo_out), ("stderr", demo_err)] + [
            (p.name, _text(p)) for p in sorted(out_dir.glob("*.log"))]:
        assert "Traceback" not in text, f"{name}: {text[text.find('Traceback'):][:3000]}"

    # The mission decides as it does without any of it.
    assert demo.returncode == 0, demo_out + demo_err
    assert re.search(r"inconclusive at t = [\d.]+ s: ", demo_out), demo_out
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["radioactive"] is None and summary["decision"] == "inconclusive", summary
    assert summary["pmd_bound"] > cfg.detection.max_pmd, summary
    assert "not enough information" in summary["decision_reason"] or \
        "above max_pmd" in summary["decision_reason"], summary["decision_reason"]
    decision_line = next(ln for ln in _text(out_dir / "gcs-serve.log").splitlines() if "DECISION:" in ln)
    assert "inconclusive" in decision_line and not re.search(r"\d{13}", decision_line), decision_line
    detections = [json.loads(ln)["payload"] for ln in (out_dir / "zenoh.jsonl").read_text().splitlines()
                  if '"radswarm/default/detection"' in ln and '"payload"' in ln]
    assert detections and all(d["threshold"] is None or abs(d["threshold"]) < 1e300 for d in detections)
    assert any(d["threshold"] is None and d["feasible"] is False for d in detections)
    _check_safety(summary, cfg.safety.d1_m, cfg.safety.d2_m)
    assert spread_s >= GARBAGE_SPREAD_S * 0.99

    # No link lost.
    gcs_log, sitl_log = _text(out_dir / "gcs-serve.log"), _text(out_dir / "sitl-sim.log")
    assert "link lost" not in gcs_log
    assert all(v["link_losses"] == 0 for v in summary["vehicles"].values()), summary["vehicles"]

    # What was sent to each port, as its link must count it.
    n = len(sysids)
    want_gcs = {k: Counter() for k in sysids}
    want_sitl = {k: Counter() for k in sysids}
    for item in plan:
        k = sysids[item.target % n]
        if item.target < n:   # the station's port: a stranger's datagram is dropped unparsed
            want_gcs[k]["stranger" if item.via != "spoofed" else item.label] += 1
        else:                 # the vehicle's: every datagram is parsed, a stranger's then dropped
            want_sitl[k]["messages" if item.label in ("wrong_sysid", "heartbeat") else item.label] += 1
            want_sitl[k]["strangers" if item.via != "spoofed" else "from_peer"] += 1
    station = {s["sysid"]: s for s in _link_stats(gcs_log)}
    vehicle = {s["name"]: s for s in _link_stats(sitl_log)}
    assert sorted(station) == sysids, gcs_log[-3000:]
    kernel_drops = 0
    for k in sysids:
        g, want = station[k], want_gcs[k]
        v, vwant = vehicle[f"sysid {k} offboard"], want_sitl[k]
        assert g["kernel_drops"] is not None and v["kernel_drops"] is not None
        d, vd = g["kernel_drops"], v["kernel_drops"]
        kernel_drops += d + vd
        where = f"vehicle {k}: station {g}, want {dict(want)}; vehicle {v}, want {dict(vwant)}"
        assert g["pins"] == 1 and g["link_losses"] == 0, where
        assert g["peer"] == f"{LOOPBACK}:{vehicle_port[k]}", where
        assert v["peer_changes"] == 0, where
        assert len(re.findall(rf"sysid {k} offboard: pinned", sitl_log)) == 1, where

        # The station's link: each datagram counted once; the bad ones by reason, up to the kernel's drops.
        assert g["datagrams"] == g["messages"] + g["dropped"] + g["stranger"], where
        for reason in (*_FRAMER, "wrong_sysid"):
            assert want[reason] - d <= g[reason] <= want[reason], (reason, where)
        assert g["rejected_signature"] == g["unsigned"] == g["bad_value"] == 0, where
        # The vehicle's own datagrams before its first heartbeat are a stranger's too.
        assert want["stranger"] - d <= g["stranger"] <= want["stranger"] + PREPIN_MAX, where

        # Vehicle -> station: every frame of the vehicle's link in its tlog, no sequence number skipped.
        frames = _tlog_frames(out_dir / f"vehicle-{k}.tlog")
        seqs = [seq for src, seq in frames if src == k]
        gaps = [(i, a, b) for i, (a, b) in enumerate(itertools.pairwise(seqs)) if (b - a) % 256 != 1]
        assert not gaps, (f"vehicle {k}: {len(gaps)} gaps in {len(seqs)} frames", gaps[:10])
        assert len(seqs) > 1000 and len(frames) == g["messages"], where
        assert len(frames) - len(seqs) == g["wrong_sysid"], where

        # The vehicle's link: each bad datagram counted by reason, a stranger's as such too.
        for reason in _FRAMER:
            assert vwant[reason] - vd <= v[reason] <= vwant[reason], (reason, where)
        assert v["rejected_signature"] == 0, where
        assert vwant["strangers"] - vd <= v["strangers"] <= vwant["strangers"], where
        # Station -> vehicle: every frame the station sent was read and decoded there. A datagram the
        # kernel dropped could have been one of them: that is a frame lost too.
        assert v["datagrams"] - v["strangers"] - vwant["from_peer"] == g["sent"], where
        assert v["messages"] - vwant["messages"] == g["sent"], where
    # The kernel kept up (its drops make the counts above bounds, not equalities; here at most 1 %).
    assert kernel_drops <= GARBAGE_DATAGRAMS // 100, kernel_drops
