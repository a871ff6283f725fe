"""The fault-injection relay (radswarm_tools.impair): its pure core, its scenario files, its command line,
and the relay process end to end over real UDP and TCP on loopback.

The core's statistics are checked over 10^4 seeded packets against binomial tolerances (4.5 σ);
the process tests start ``python -m radswarm_tools.impair`` with listen port 0 and read the
ports it bound, its scenario clock (``t0_monotonic``) and its counters from its JSON lines.
Every wait is on a condition with a time limit; the only clock waits are for scenario instants.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import wait_for
from sitl_helpers import MAV, SitlProcess, command, heartbeat_of

from protocol.mavlink import connect
from protocol.session import open_session, session_config
from radswarm_tools.impair.cli import main
from radswarm_tools.impair.core import TCP_RTO_S, Impairer, Impairment, Timeline, plan_chunk
from radswarm_tools.impair.scenario import Phase, ScenarioError, Schedule, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parent.parent
N = 10_000


def _tol(n: int, p: float) -> float:
    """4.5 binomial standard deviations of a count of ``n`` trials at probability ``p``."""
    return 4.5 * math.sqrt(n * p * (1 - p))


def _impairer(imp: Impairment, seed: int = 1, link: str = "l", direction: Any = "a_to_b") -> Impairer:
    return Impairer(Schedule(imp).timeline(link, direction), seed, link, direction)


def _packets(n: int = N) -> list[bytes]:
    return [struct.pack("<I", k) + bytes(28) for k in range(n)]


# --------------------------------------------------------------------------- the pure core


def test_loss_is_binomial() -> None:
    imp = _impairer(Impairment(loss=0.2))
    dropped = sum(imp.datagram(k * 1e-3, p).dropped for k, p in enumerate(_packets()))
    assert abs(dropped - 0.2 * N) < _tol(N, 0.2)


def test_no_impairment_passes_every_packet_unchanged_at_once() -> None:
    imp = _impairer(Impairment())
    for k, p in enumerate(_packets(1000)):
        v = imp.datagram(k * 1e-3, p)
        assert v.sends == ((k * 1e-3, p),)
        assert not (v.dropped or v.delayed or v.corrupted or v.duplicated or v.reordered)


def test_delay_and_jitter_stay_in_their_bounds() -> None:
    imp = _impairer(Impairment(delay_s=0.05, jitter_s=0.02))
    delays = np.array([imp.datagram(1.0, p).sends[0][0] - 1.0 for p in _packets()])
    assert delays.min() >= 0.03 - 1e-12
    assert delays.max() <= 0.07 + 1e-12
    assert delays.min() < 0.031 and delays.max() > 0.069  # the whole range is used
    assert abs(delays.mean() - 0.05) < 4.5 * 0.04 / math.sqrt(12 * N)  # uniform: σ = width / √12


def test_jitter_wider_than_the_delay_is_clipped_at_zero() -> None:
    imp = _impairer(Impairment(delay_s=0.01, jitter_s=0.02))
    delays = np.array([imp.datagram(0.0, p).sends[0][0] for p in _packets()])
    assert delays.min() == 0.0
    assert abs(np.mean(delays == 0.0) - 0.25) < _tol(N, 0.25) / N


def test_duplicates_are_identical_copies() -> None:
    imp = _impairer(Impairment(duplicate=0.1))
    verdicts = [imp.datagram(0.5, p) for p in _packets()]
    dup = [v for v in verdicts if v.duplicated]
    assert abs(len(dup) - 0.1 * N) < _tol(N, 0.1)
    assert all(len(v.sends) == 2 and v.sends[0] == v.sends[1] for v in dup)
    assert all(len(v.sends) == 1 for v in verdicts if not v.duplicated)


def test_reordering_holds_packets_back_so_later_ones_overtake() -> None:
    imp = _impairer(Impairment(reorder=0.1, reorder_s=0.02))
    packets = _packets()
    verdicts = [imp.datagram(k * 1e-3, p) for k, p in enumerate(packets)]  # 1 kHz
    held = [k for k, v in enumerate(verdicts) if v.reordered]
    assert abs(len(held) - 0.1 * N) < _tol(N, 0.1)
    for k in held:
        assert verdicts[k].sends[0][0] == pytest.approx(k * 1e-3 + 0.02)
    order = [p for _, p in sorted((v.sends[0] for v in verdicts), key=lambda s: s[0])]
    assert sorted(order) == sorted(packets) and order != packets
    # a packet held back 20 ms at 1 kHz is overtaken by the ~19 after it
    k = held[0]
    assert order.index(packets[k]) > order.index(packets[k + 10])


def test_corruption_flips_one_bit_and_keeps_the_length() -> None:
    imp = _impairer(Impairment(corrupt=0.3))
    n_corrupt = 0
    for p in _packets():
        v = imp.datagram(0.0, p)
        out = v.sends[0][1]
        assert len(out) == len(p)
        bits = sum(bin(a ^ b).count("1") for a, b in zip(out, p, strict=True))
        assert bits == (1 if v.corrupted else 0)
        n_corrupt += v.corrupted
    assert abs(n_corrupt - 0.3 * N) < _tol(N, 0.3)


def test_an_outage_drops_everything_in_its_window_in_its_direction_only() -> None:
    sched = Schedule(phases=(Phase(link="l", direction="a_to_b", from_s=1.0, to_s=2.0, down=True),))
    ab, ba = (Impairer(sched.timeline("l", d), 1, "l", d) for d in ("a_to_b", "b_to_a"))
    other = Impairer(sched.timeline("m", "a_to_b"), 1, "m", "a_to_b")
    for k, p in enumerate(_packets(3000)):
        t = k * 1e-3
        assert ab.datagram(t, p).dropped == (1.0 <= t < 2.0)
        assert not ba.datagram(t, p).dropped
        assert not other.datagram(t, p).dropped


def test_a_tcp_chunk_is_never_lost_stalls_through_an_outage_and_keeps_its_bytes() -> None:
    tl = Schedule(Impairment(delay_s=0.01, loss=0.3, duplicate=1.0, reorder=1.0),
                  (Phase(from_s=1.0, to_s=2.0, down=True),)).timeline("l", "a_to_b")
    rng = np.random.default_rng(0)
    retransmitted = 0
    for k in range(N):
        t = 3.0 * k / N
        u = rng.random(6).tolist()
        v = plan_chunk(tl, t, b"chunk", u)
        assert not v.dropped and not v.duplicated and not v.reordered
        ((at, data),) = v.sends
        assert data == b"chunk"
        start = 2.0 if 1.0 <= t < 2.0 else t  # stalled until the link is back
        assert at == pytest.approx(start + 0.01 + (TCP_RTO_S if v.retransmitted else 0.0))
        retransmitted += v.retransmitted
    assert abs(retransmitted - 0.3 * N) < _tol(N, 0.3)
    never = Schedule(phases=(Phase(from_s=1.0, down=True),)).timeline("l", "a_to_b")
    assert plan_chunk(never, 5.0, b"x", [0.5] * 6).sends == ((math.inf, b"x"),)


def test_same_seed_same_drop_pattern() -> None:
    def pattern(seed: int, link: str = "l", corrupt: float = 0.0) -> list[bool]:
        imp = _impairer(Impairment(loss=0.2, corrupt=corrupt), seed=seed, link=link)
        return [imp.datagram(k * 1e-3, p).dropped for k, p in enumerate(_packets(2000))]

    assert pattern(7) == pattern(7)
    assert pattern(7) != pattern(8)
    assert pattern(7) != pattern(7, link="other")  # each link direction has its own stream
    assert pattern(7) == pattern(7, corrupt=0.5)  # other settings leave the loss pattern alone


def test_phases_layer_in_file_order_over_the_base() -> None:
    sched = Schedule(Impairment(delay_s=0.1), (
        Phase(from_s=10.0, to_s=20.0, loss=0.2),
        Phase(link="x", direction="b_to_a", from_s=15.0, to_s=30.0, loss=0.5, down=True),
    ))
    x_ba, x_ab = sched.timeline("x", "b_to_a"), sched.timeline("x", "a_to_b")
    y_ba = sched.timeline("y", "b_to_a")
    assert x_ba.at(5.0) == Impairment(delay_s=0.1)
    assert x_ba.at(12.0) == Impairment(delay_s=0.1, loss=0.2)
    assert x_ba.at(16.0) == Impairment(delay_s=0.1, loss=0.5, down=True)
    assert x_ba.at(25.0) == Impairment(delay_s=0.1, loss=0.5, down=True)
    assert x_ba.at(30.0) == Impairment(delay_s=0.1)
    assert x_ab.at(16.0) == y_ba.at(16.0) == Impairment(delay_s=0.1, loss=0.2)
    assert x_ba.down_starts() == (15.0,)
    assert x_ba.up_at(17.0) == 30.0 and x_ba.up_at(5.0) == 5.0


def test_out_of_range_values_are_refused_by_the_core() -> None:
    with pytest.raises(ValueError, match="loss"):
        Impairment(loss=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        Impairment(delay_s=math.nan)
    with pytest.raises(ValueError, match="increasing"):
        Timeline((0.0, 2.0, 1.0), (Impairment(),) * 3)


# --------------------------------------------------------------------------- scenario files


def test_the_example_scenario_scripts_what_its_comments_say() -> None:
    phases = load_scenario(ROOT / "configs/impair-example.toml", links={"mav1", "mav2", "mav3", "zenoh"})
    sched = Schedule(phases=phases)
    for d in ("a_to_b", "b_to_a"):
        mav2, mav1, zenoh = (sched.timeline(n, d) for n in ("mav2", "mav1", "zenoh"))
        assert mav2.at(19.9) == Impairment() and mav2.at(20.0) == Impairment(loss=0.2)
        assert mav2.at(30.0) == Impairment()
        assert mav2.at(40.0).down and mav2.at(44.9).down and not mav2.at(45.0).down
        assert mav1.values == (Impairment(),)
        assert zenoh.values == (Impairment(delay_s=0.05, jitter_s=0.02),)


@pytest.mark.parametrize(("text", "message"), [
    ("[[phase]]\nlose = 0.2\n", "phase[0].lose = 0.2: unknown key; known keys here: link, direction"),
    ("[[phase]]\n[[phase]]\nloss = 1.5\n", "phase[1].loss = 1.5: must be float <= 1.0"),
    ("[[phase]]\nloss = 'high'\n", "phase[0].loss = 'high': must be float, got str"),
    ("[[phase]]\ndelay_s = -0.1\n", "phase[0].delay_s = -0.1: must be float >= 0.0"),
    ("[[phase]]\ndirection = 'up'\n", "phase[0].direction = 'up': must be one of 'both', 'a_to_b', 'b_to_a'"),
    ("[[phase]]\ndown = 1\n", "phase[0].down = 1: must be bool, got int"),
    ("[[phase]]\nfrom_s = 30\nto_s = 20\n", "phase[0].to_s = 20.0: must be after from_s (30.0)"),
    ("[[phase]]\nlink = 'mav9'\n",
     "phase[0].link = 'mav9': no such link on the command line (links: mav1, zenoh)"),
    ("[phase]\nloss = 0.1\n",
     "phase = {'loss': 0.1}: must be array, got object (write each phase as a [[phase]] table)"),
    ("seed = 3\n", "seed = 3: unknown key; known keys here: phase"),
    ("[[phase]\n", "<toml> = '<document>': not valid TOML"),
])
def test_a_broken_scenario_names_its_key(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text, where="s.toml", links={"mav1", "zenoh"})
    assert str(err.value).startswith(f"s.toml: {message}"), str(err.value)


# --------------------------------------------------------------------------- command line


LINK = ["--udp", "a=127.0.0.1:0,127.0.0.1:2"]


@pytest.mark.parametrize(("argv", "message"), [
    ([], "error: give at least one link"),
    (["--udp", "mav1=127.0.0.1:14540"], "error: argument --udp: 'mav1=127.0.0.1:14540': a link is NAME="),
    (["--udp", "mav1=127.0.0.1:14540,127.0.0.1:0"], "port must be in 1..65535"),
    (["--tcp", "bad name=127.0.0.1:1,127.0.0.1:2"], "a link name is letters"),
    ([*LINK, "--udp", "a=127.0.0.1:0,127.0.0.1:3"], "link name given twice: a"),
    ([*LINK, "--loss", "1.2"], "error: argument --loss: '1.2': must be a number"),
    ([*LINK, "--delay", "nan"], "error: argument --delay: 'nan'"),
    ([*LINK, "--seed", "-1"], "error: argument --seed: '-1'"),
    ([*LINK, "--stats", "0"], "error: argument --stats: '0'"),
    ([*LINK, "--scenario", "/no/such.toml"],
     "error: /no/such.toml: <file> = '/no/such.toml': cannot be read"),
    ([*LINK, "--scenario", str(ROOT / "configs/impair-example.toml")],
     "phase[0].link = 'mav2': no such link on the command line (links: a)"),
])
def test_bad_input_is_one_error_line_and_exit_code_2(argv: list[str], message: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as ex:
        main(argv)
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err, err


def test_help_and_the_console_script() -> None:
    script = Path(sys.executable).with_name("radswarm-impair")
    for cmd in ([sys.executable, "-m", "radswarm_tools.impair", "--help"], [str(script), "--help"]):
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        for word in ("--udp NAME=LISTEN_HOST:PORT,TARGET_HOST:PORT", "--scenario", "[[phase]]",
                     "--tcp-outage", "t0_monotonic"):
            assert word in out.stdout


def test_a_port_in_use_is_an_error_with_exit_code_1() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "radswarm_tools.impair", "--udp",
                              f"a=127.0.0.1:{port},127.0.0.1:9"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 1
    assert out.stderr.startswith(f"error: a: cannot open udp 127.0.0.1:{port} -> 127.0.0.1:9"), out.stderr


# --------------------------------------------------------------------------- the relay process


class RelayProcess:
    """``python -m radswarm_tools.impair ARGS --stats 0.05`` and its JSON lines, read on a thread."""

    def __init__(self, *args: str) -> None:
        cmd = [sys.executable, "-m", "radswarm_tools.impair", "--stats", "0.05", *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.events: list[dict[str, Any]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        wait_for(lambda: self.events or self.proc.poll() is not None, 30, what="the relay's ready line")
        if not self.events:
            pytest.fail(f"the relay exited: {self.proc.communicate(timeout=5)[1]}")
        self.ready = self.events[0]
        assert self.ready["event"] == "ready"
        self.t0: float = self.ready["t0_monotonic"]

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.events.append(json.loads(line))

    def port(self, link: str) -> int:
        return int(self.ready["links"][link]["listen"].rsplit(":", 1)[1])

    def counter(self, link: str, direction: str, key: str) -> int:
        stats = [e for e in self.events if e["event"] == "stats"]
        return stats[-1]["links"][link][direction][key] if stats else 0

    def stop(self) -> dict[str, Any]:
        """SIGTERM, and the final counters (by link)."""
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(10)
        self._reader.join(10)
        assert self.proc.returncode == 0, self.proc.stderr.read() if self.proc.stderr else ""
        final = self.events[-1]
        assert final["event"] == "stats" and final["final"]
        return final["links"]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


@contextlib.contextmanager
def relay(*args: str) -> Iterator[RelayProcess]:
    r = RelayProcess(*args)
    try:
        yield r
    finally:
        r.kill()


class UdpEcho:
    """A UDP server that answers every datagram to its sender, as ``udpin`` does; records arrivals."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.arrivals: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.arrivals.append((time.monotonic(), data))
            self.sock.sendto(data, addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close()


class Receiver:
    """Datagrams arriving on a socket, with their arrival times, read on a thread."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        sock.settimeout(0.1)
        self.got: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(TimeoutError):
                data = self.sock.recv(65536)
                self.got.append((time.monotonic(), data))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.fixture
def echo() -> Iterator[UdpEcho]:
    e = UdpEcho()
    yield e
    e.close()


@pytest.fixture
def client() -> Iterator[socket.socket]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind(("127.0.0.1", 0))
    yield s
    s.close()


@pytest.mark.timeout(60)
def test_udp_loss_end_to_end(echo: UdpEcho, client: socket.socket) -> None:
    n, p = 3000, 0.3
    with relay("--udp", f"mav=127.0.0.1:0,127.0.0.1:{echo.port}", "--loss", str(p), "--seed", "3") as r:
        rx = Receiver(client)
        start = time.monotonic()
        for k in range(n):  # paced at 3 kHz, well under what the relay and a default buffer take
            while time.monotonic() < start + k / 3000:
                pass
            client.sendto(struct.pack("<I", k), ("127.0.0.1", r.port("mav")))
        wait_for(lambda: r.counter("mav", "a_to_b", "packets_in") == n, 20,
                 what="the relay to read every datagram")
        wait_for(lambda: r.counter("mav", "b_to_a", "packets_in") == len(echo.arrivals), 20,
                 what="the relay to read every echo")
        wait_for(lambda: len(rx.got) == r.counter("mav", "b_to_a", "packets_out"), 20, what="the echoes")
        final = r.stop()["mav"]
        rx.close()
    through = len(echo.arrivals)
    assert abs((n - through) - p * n) < _tol(n, p)  # loss measured at the far end
    ab, ba = final["a_to_b"], final["b_to_a"]
    assert ab["packets_in"] == n and ab["dropped"] == n - through == n - ab["packets_out"]
    assert ba["packets_in"] == through and len(rx.got) == ba["packets_out"] == through - ba["dropped"]
    assert abs(ba["dropped"] - p * through) < _tol(through, p)
    assert ab["errors"] == ba["errors"] == 0


@pytest.mark.timeout(60)
def test_udp_delay_end_to_end_and_replies_reach_the_sender(echo: UdpEcho, client: socket.socket) -> None:
    delay, jitter, n = 0.05, 0.01, 20
    with relay("--udp", f"mav=127.0.0.1:0,127.0.0.1:{echo.port}",
               "--delay", str(delay), "--jitter", str(jitter)) as r:
        rx = Receiver(client)
        sent = {}
        for k in range(n):
            sent[k] = time.monotonic()
            client.sendto(struct.pack("<I", k), ("127.0.0.1", r.port("mav")))
            wait_for(lambda k=k: len(rx.got) == k + 1, 10, interval=0.001, what=f"echo {k}")
        final = r.stop()["mav"]
        rx.close()
    one_way = [t - sent[struct.unpack("<I", d)[0]] for t, d in echo.arrivals]
    rtt = [t - sent[struct.unpack("<I", d)[0]] for t, d in rx.got]
    assert len(one_way) == len(rtt) == n
    assert min(one_way) >= delay - jitter
    assert min(rtt) >= 2 * (delay - jitter)
    assert np.median(one_way) < delay + jitter + 0.05  # the relay adds little on top
    assert final["a_to_b"]["delayed"] == final["b_to_a"]["delayed"] == n


@pytest.mark.timeout(90)
def test_a_mavlink_pair_talks_through_the_relay() -> None:
    """sitl-sim sends to the relay, which forwards to a udpin listener (where gcs serve would listen);
    the listener's command reaches the vehicle and its ACK comes back."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        gcs_port = s.getsockname()[1]
    sitl = SitlProcess(1, listen_offboard=False, listen_gcs=False)
    gcs = connect(f"udpin:127.0.0.1:{gcs_port}")
    try:
        link = f"mav1=127.0.0.1:{sitl.port(0)},127.0.0.1:{gcs_port}"
        with relay("--udp", link, "--delay", "0.02") as r, sitl:
            assert heartbeat_of(gcs, 1, timeout=30) is not None, "no heartbeat through the relay"
            result = command(gcs, 1, MAV.MAV_CMD_REQUEST_MESSAGE, [MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION],
                             timeout=3)
            assert result == MAV.MAV_RESULT_ACCEPTED
            final = r.stop()["mav1"]
        assert final["a_to_b"]["packets_out"] > 0 and final["b_to_a"]["packets_out"] > 0
    finally:
        gcs.close()


@pytest.mark.timeout(60)
def test_a_udp_target_that_is_not_there_is_counted_and_the_relay_carries_on(client: socket.socket) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        nobody = s.getsockname()[1]
    with relay("--udp", f"mav=127.0.0.1:0,127.0.0.1:{nobody}") as r:
        def refused() -> bool:
            client.sendto(b"anyone?", ("127.0.0.1", r.port("mav")))
            return r.counter("mav", "a_to_b", "errors") > 0  # ICMP port unreachable came back

        wait_for(refused, 10, interval=0.05, what="the relay to count the refusals")
        final = r.stop()["mav"]
    assert final["a_to_b"]["packets_out"] == final["a_to_b"]["packets_in"] > 0


# --------------------------------------------------------------------------- TCP


class TcpEcho:
    """A TCP server that echoes every connection (and passes EOF back), one thread per connection."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(0.1)
        self.port = self.server.getsockname()[1]
        self.accepted = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except TimeoutError:
                continue
            self.accepted += 1
            t = threading.Thread(target=self._echo, args=(conn,), daemon=True)
            self._threads.append(t)
            t.start()

    @staticmethod
    def _echo(conn: socket.socket) -> None:
        with conn, contextlib.suppress(OSError):
            while data := conn.recv(65536):
                conn.sendall(data)
            conn.shutdown(socket.SHUT_WR)

    def close(self) -> None:
        self._stop.set()
        self._threads[0].join(5)
        self.server.close()


@pytest.fixture
def tcp_echo() -> Iterator[TcpEcho]:
    e = TcpEcho()
    yield e
    e.close()


def _exchange(port: int, payload: bytes, timeout: float = 20.0) -> bytes:
    """Send ``payload`` through a new connection (on a thread, so the echo never blocks), half-close,
    and return everything read until EOF."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        def send() -> None:
            s.sendall(payload)
            s.shutdown(socket.SHUT_WR)

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        got = bytearray()
        while chunk := s.recv(1 << 16):
            got += chunk
        sender.join(timeout)
    return bytes(got)


def _until(t: float) -> None:
    """Wait for the machine's monotonic clock to reach ``t`` (a scenario instant)."""
    wait_for(lambda: time.monotonic() >= t, max(0.0, t - time.monotonic()) + 5, interval=0.005,
             what=f"monotonic time {t}")


def _round_trip(s: socket.socket, msg: bytes) -> tuple[bytes, float]:
    s.sendall(msg)
    got = b""
    while len(got) < len(msg):
        chunk = s.recv(len(msg) - len(got))
        if not chunk:
            break
        got += chunk
    return got, time.monotonic()


@pytest.mark.timeout(60)
def test_tcp_bytes_arrive_intact_through_delay_jitter_and_loss(tcp_echo: TcpEcho) -> None:
    payload = os.urandom(2 << 20)
    n_small = 50
    with relay("--tcp", f"z=127.0.0.1:0,127.0.0.1:{tcp_echo.port}", "--delay", "0.005", "--jitter", "0.005",
               "--loss", "0.1", "--seed", "2") as r:
        # Round trips first: one message is one chunk, so which chunks are "lost" is the seed's
        # doing alone, and the retransmissions below are certain, not likely.
        with socket.create_connection(("127.0.0.1", r.port("z")), timeout=10) as s:
            for k in range(n_small):
                msg = b"message %03d" % k
                assert _round_trip(s, msg)[0] == msg
        assert _exchange(r.port("z"), payload) == payload
        final = r.stop()["z"]
    assert final["connections"] == 2 and final["open"] == 0
    for d in ("a_to_b", "b_to_a"):
        c = final[d]
        assert c["bytes_in"] == c["bytes_out"] == len(payload) + n_small * len(b"message 000")
        assert c["corrupted"] == c["dropped"] == c["errors"] == 0
        assert c["retransmitted"] > 0 and c["delayed"] == c["packets_in"]


@pytest.mark.timeout(60)
def test_tcp_corruption_flips_bits_in_the_stream(tcp_echo: TcpEcho) -> None:
    payload = bytes(1 << 16)
    with relay("--tcp", f"z=127.0.0.1:0,127.0.0.1:{tcp_echo.port}", "--corrupt", "1", "--seed", "4") as r:
        got = _exchange(r.port("z"), payload)
        final = r.stop()["z"]
    assert len(got) == len(payload)
    flips = final["a_to_b"]["corrupted"] + final["b_to_a"]["corrupted"]
    assert flips == final["a_to_b"]["packets_in"] + final["b_to_a"]["packets_in"]  # every chunk, each way
    ones = sum(bin(b).count("1") for b in got)  # each flip toggles one bit of the zeros sent
    assert 0 < ones <= flips and ones % 2 == flips % 2


def _outage_file(tmp_path: Path, direction: str, from_s: float, to_s: float) -> str:
    path = tmp_path / "outage.toml"
    path.write_text(f'[[phase]]\nlink = "z"\ndirection = "{direction}"\nfrom_s = {from_s}\n'
                    f"to_s = {to_s}\ndown = true\n")
    return str(path)


@pytest.mark.timeout(60)
def test_a_tcp_outage_stalls_the_connection_until_the_link_is_back(tcp_echo: TcpEcho, tmp_path: Path) -> None:
    begin, end = 1.0, 2.5
    with relay("--tcp", f"z=127.0.0.1:0,127.0.0.1:{tcp_echo.port}",
               "--scenario", _outage_file(tmp_path, "both", begin, end)) as r, \
            socket.create_connection(("127.0.0.1", r.port("z")), timeout=10) as s:
        got, at = _round_trip(s, b"before")
        assert got == b"before" and at < r.t0 + begin
        _until(r.t0 + begin + 0.1)
        sent = time.monotonic()
        got, at = _round_trip(s, b"during")
        assert sent < r.t0 + end, "the test sent after the outage: machine too slow to check the stall"
        assert got == b"during" and at >= r.t0 + end  # held, then delivered: the connection survived
        got, _ = _round_trip(s, b"after")
        assert got == b"after"
        final = r.stop()["z"]
    assert final["connections"] == 1 and final["a_to_b"]["dropped"] == 0


@pytest.mark.timeout(60)
def test_a_tcp_outage_in_close_mode_closes_connections_and_refuses_new_ones(tcp_echo: TcpEcho,
                                                                            tmp_path: Path) -> None:
    begin, end = 1.0, 2.0

    def closed(s: socket.socket) -> bool:
        try:
            return s.recv(1) == b""
        except ConnectionResetError:
            return True

    with relay("--tcp", f"z=127.0.0.1:0,127.0.0.1:{tcp_echo.port}", "--tcp-outage", "close",
               "--scenario", _outage_file(tmp_path, "a_to_b", begin, end)) as r:
        with socket.create_connection(("127.0.0.1", r.port("z")), timeout=10) as s:
            assert _round_trip(s, b"before")[0] == b"before"
            assert closed(s)  # blocks until the outage closes it (one direction down closes both)
            assert time.monotonic() >= r.t0 + begin
        with socket.create_connection(("127.0.0.1", r.port("z")), timeout=10) as s:
            assert closed(s)
            assert time.monotonic() < r.t0 + end
        _until(r.t0 + end)
        with socket.create_connection(("127.0.0.1", r.port("z")), timeout=10) as s:
            assert _round_trip(s, b"after")[0] == b"after"
        final = r.stop()["z"]
    assert final["connections"] == 3 and tcp_echo.accepted == 2


@pytest.mark.timeout(60)
def test_a_zenoh_client_reaches_its_router_through_the_relay() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        router_port = s.getsockname()[1]
    router_ep = f"tcp/127.0.0.1:{router_port}"
    got: list[bytes] = []
    with open_session(session_config("router", connect=(), listen=(router_ep,))) as router, \
            relay("--tcp", f"zenoh=127.0.0.1:0,127.0.0.1:{router_port}", "--delay", "0.02") as r:
        sub = router.declare_subscriber("radswarm/test/**",
                                        lambda sample: got.append(sample.payload.to_bytes()))
        with open_session(session_config("client", connect=(f"tcp/127.0.0.1:{r.port('zenoh')}",))) as c:
            def put_and_check() -> bool:
                c.put("radswarm/test/ping", b"through the relay")
                return bool(got)

            wait_for(put_and_check, 20, interval=0.1, what="a sample through the relay")
        sub.undeclare()
        final = r.stop()["zenoh"]
    assert got[0] == b"through the relay"
    assert final["connections"] >= 1 and final["a_to_b"]["bytes_out"] > 0 and final["b_to_a"]["bytes_out"] > 0
