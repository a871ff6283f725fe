"""``gcs dashboard``: a real router, a real publisher, the real command, plain HTTP clients.

The event stream and the snapshot must be the Zenoh REST plugin's format, so that a page runs
unchanged against zenohd.
"""

from __future__ import annotations

import base64
import http.client
import json
import queue
import re
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from conftest import free_port, stop_process, wait_for

from gcs.dashboard.server import Hub, KeyExprError, parse_key_expr, rest_sample
from protocol.session import open_session, session_config
from protocol.topics import FleetKeys, Formation, VehicleState, encode

BIN = Path(sys.executable).parent
FLEET = "dashtest"
KEYS = FleetKeys(FLEET)
JSON = zenoh.Encoding.APPLICATION_JSON
FIELDS = {"key", "value", "encoding", "timestamp"}


class SseReader:
    """A raw HTTP/1.1 SSE client on a socket; events land in a queue from a reader thread."""

    def __init__(self, port: int, path: str, rcvbuf: int | None = None, read: bool = True) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(10.0)
        self.sock.connect(("127.0.0.1", port))
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n"
                          .encode())
        self.file = self.sock.makefile("rb")
        self.status = self.file.readline().decode()
        self.headers: dict[str, str] = {}
        while (line := self.file.readline().decode().strip()):
            k, _, v = line.partition(":")
            self.headers[k.strip().lower()] = v.strip()
        self.events: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue()
        self.comments: list[str] = []
        self.raw: list[list[str]] = []
        if read:
            self.start()

    def start(self) -> None:
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        # Chunked transfer encoding: one chunk-size line, then the chunk.
        buf = b""
        try:
            while True:
                size = int(self.file.readline().strip(), 16)
                if size == 0:
                    return
                buf += self.file.read(size)
                self.file.readline()
                while b"\n\n" in buf:
                    block, buf = buf.split(b"\n\n", 1)
                    lines = block.decode().split("\n")
                    self.raw.append(lines)
                    if lines[0].startswith(":"):
                        self.comments.append(lines[0])
                        continue
                    if len(lines) == 2 and lines[0].startswith("event: ") and lines[1].startswith("data: "):
                        self.events.put((lines[0][7:], json.loads(lines[1][6:])))
                    else:
                        self.events.put(("MALFORMED", {"lines": lines}))
        except (OSError, ValueError):
            return

    def next(self, timeout: float = 5.0) -> tuple[str, dict[str, Any]]:
        try:
            ev = self.events.get(timeout=timeout)
        except queue.Empty:
            pytest.fail(f"no event within {timeout} s")
        assert ev[0] != "MALFORMED", ev
        return ev

    def until(self, cond: Any, timeout: float = 5.0) -> tuple[str, dict[str, Any]]:
        while True:
            ev = self.next(timeout)
            if cond(ev):
                return ev

    def close(self) -> None:
        self.sock.close()


def get(port: int, path: str) -> tuple[int, str, str]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, r.getheader("Content-Type", ""), r.read().decode()
    finally:
        conn.close()


def start_dashboard(zenoh_ep: str, port: int, log: Path) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([str(BIN / "gcs"), "dashboard", "--connect", zenoh_ep, "--fleet", FLEET,
                             "--dashboard", f"127.0.0.1:{port}"],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)

    def up() -> bool:
        assert proc.poll() is None, log.read_text()
        try:
            return get(port, f"/{KEYS.prefix}/**")[0] == 200
        except OSError:
            return False

    wait_for(up, 10.0, 0.05, "the dashboard to answer")
    return proc


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("dashboard")
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    port = free_port(socket.SOCK_STREAM)
    with open_session(session_config("router", connect=(), listen=(zenoh_ep,))) as router, \
            open_session(session_config("client", connect=(zenoh_ep,))) as pub:
        proc = start_dashboard(zenoh_ep, port, tmp / "dashboard.log")
        try:
            # The dashboard's subscription reaches the router: a put shows up in the snapshot.
            probe = pub.declare_publisher(f"{KEYS.prefix}/probe", encoding=JSON)

            def seen() -> bool:
                probe.put(b'{"probe":true}')
                return any(s["key"] == f"{KEYS.prefix}/probe"
                           for s in json.loads(get(port, f"/{KEYS.prefix}/**")[2]))

            wait_for(seen, 10.0, 0.05, "the dashboard's subscription")
            yield {"router": router, "pub": pub, "port": port, "proc": proc, "ep": zenoh_ep, "tmp": tmp}
        finally:
            stop_process(proc, 10.0)


STATE = VehicleState(t=1.5, sysid=1, pos_enu=(1.0, 2.0, 3.0), armed=True, mode="OFFBOARD",
                     link_up=True, goal_enu=(0.5, 0.5, 1.0))


def test_sse_events_are_the_rest_plugins_format(fleet: dict[str, Any]) -> None:
    reader = SseReader(fleet["port"], f"/{KEYS.prefix}/**")
    try:
        assert reader.status.startswith("HTTP/1.1 200"), reader.status
        assert reader.headers["content-type"].startswith("text/event-stream")
        formation = Formation(t=3.0, sysids=[1, 2], goals_enu=[(0.0, 0.0, 1.0), (1.5, 0.0, 1.0)])
        fleet["pub"].put(KEYS.formation, encode(formation), encoding=JSON)
        kind, obj = reader.until(lambda ev: ev[1]["key"] == KEYS.formation)
        assert kind == "PUT"
        assert set(obj) == FIELDS
        assert obj["encoding"] == "application/json"
        assert obj["value"] == json.loads(encode(formation))  # decoded JSON, not a string
        # The router stamps samples: zenoh's Timestamp text, <NTP64 time>/<router zid in hex>.
        assert re.fullmatch(r"\d+/[0-9a-f]+", obj["timestamp"]), obj["timestamp"]
        block = next(b for b in reader.raw if KEYS.formation in b[-1])
        assert block[0] == "event: PUT" and block[1].startswith('data: {"key":')
    finally:
        reader.close()


def test_snapshot_is_the_latest_sample_per_key(fleet: dict[str, Any]) -> None:
    pub, port = fleet["pub"], fleet["port"]
    key = KEYS.state(1)
    for t in (1.0, 2.0, 3.0):
        pub.put(key, encode(msgspec.structs.replace(STATE, t=t)), encoding=JSON)

    def latest() -> list[dict[str, Any]] | None:
        status, ctype, body = get(port, f"/{KEYS.state()}")
        assert status == 200 and ctype.startswith("application/json")
        samples = json.loads(body)
        return samples if samples and samples[0]["value"]["t"] == 3.0 else None

    samples = wait_for(latest, 5.0, 0.02, "the snapshot of the last state")
    assert [s["key"] for s in samples] == [key]
    assert set(samples[0]) == FIELDS and samples[0]["encoding"] == "application/json"
    assert samples[0]["value"] == json.loads(encode(msgspec.structs.replace(STATE, t=3.0)))
    # The formation is not a state: it is outside the requested key expression.
    assert all(s["key"].endswith("/state") for s in samples)


def test_non_json_payloads_pass_as_the_rest_plugin_would(fleet: dict[str, Any]) -> None:
    reader = SseReader(fleet["port"], f"/{KEYS.prefix}/raw/*")
    try:
        raw = b"\xff\x00not json"
        fleet["pub"].put(f"{KEYS.prefix}/raw/bytes", raw)  # no encoding: zenoh/bytes
        _, obj = reader.next()
        assert obj["encoding"] == "zenoh/bytes" and base64.b64decode(obj["value"]) == raw
        fleet["pub"].put(f"{KEYS.prefix}/raw/broken", b"{not json", encoding=JSON)
        _, obj = reader.next()
        assert obj["encoding"] == "application/json" and base64.b64decode(obj["value"]) == b"{not json"
        fleet["pub"].put(f"{KEYS.prefix}/raw/text", "héllo", encoding=zenoh.Encoding.TEXT_PLAIN)
        _, obj = reader.next()
        assert (obj["key"], obj["value"]) == (f"{KEYS.prefix}/raw/text", "héllo")
        assert obj["encoding"] == "text/plain"
    finally:
        reader.close()


def test_liveliness_tokens_are_events(fleet: dict[str, Any]) -> None:
    reader = SseReader(fleet["port"], f"/{KEYS.alive()}")
    try:
        token = fleet["pub"].liveliness().declare_token(KEYS.alive("vehicle-7"))
        kind, obj = reader.next()
        assert (kind, obj["key"], obj["value"]) == ("PUT", KEYS.alive("vehicle-7"), None)
        assert any(s["key"] == KEYS.alive("vehicle-7")
                   for s in json.loads(get(fleet["port"], f"/{KEYS.alive()}")[2]))
        token.undeclare()
        kind, obj = reader.next()
        assert (kind, obj["key"]) == ("DELETE", KEYS.alive("vehicle-7"))
        assert json.loads(get(fleet["port"], f"/{KEYS.alive()}")[2]) == []
    finally:
        reader.close()


@pytest.mark.parametrize(("path", "why"), [
    ("/radswarm/other/**", "outside this dashboard's fleet"),
    ("/radswarm/**", "outside this dashboard's fleet"),
    ("/favicon.ico", "outside this dashboard's fleet"),
    (f"/{KEYS.prefix}//x", "empty chunks"),
    (f"/{KEYS.prefix}/**/**", "canon"),
    (f"/{KEYS.prefix}/a*b", "may only be preceded"),
])
def test_bad_key_expressions_are_400(fleet: dict[str, Any], path: str, why: str) -> None:
    status, _, body = get(fleet["port"], path)
    assert status == 400 and why in body and body.startswith("error: ")
    assert " at /" not in body  # no Rust source locations
    assert fleet["proc"].poll() is None


PAGE_FILES = ("main.js", "model.js", "draw.js", "dashboard.css")


def test_index_page_and_its_modules(fleet: dict[str, Any]) -> None:
    status, ctype, body = get(fleet["port"], "/")
    assert status == 200 and ctype.startswith("text/html")
    assert f'content="{KEYS.prefix}"' in body and 'type="module" src="/static/main.js"' in body
    texts = [body]
    for name in PAGE_FILES:
        status, ctype, text = get(fleet["port"], f"/static/{name}")
        assert status == 200, name
        assert ctype.startswith("text/css" if name.endswith(".css") else "text/javascript"), ctype
        texts.append(text)
    assert "new EventSource(" in texts[1]
    for text in texts:
        assert "http://" not in text and "https://" not in text  # nothing fetched from elsewhere
    for bad in ("/static/nope.js", "/static/..%2Fserver.py", "/static/server.py"):
        status, _, text = get(fleet["port"], bad)
        assert status == 404 and text.startswith("error: "), bad


def test_scenario_and_replay_endpoints_of_a_live_dashboard(fleet: dict[str, Any]) -> None:
    status, ctype, body = get(fleet["port"], "/scenario.json")
    assert status == 200 and ctype.startswith("application/json")
    world = json.loads(body)
    # No --config: the built-in paper world with the default separations.
    assert world["name"] == "paper" and (world["d1_m"], world["d2_m"]) == (1.5, 0.5)
    assert world["workspace"] == {"min": [-15.0, -15.0, 0.0], "max": [15.0, 15.0, 10.0]}
    assert len(world["obstacles"]) == 8 and world["obstacles"][0]["kind"] == "box"
    status, _, body = get(fleet["port"], "/replay.json")
    assert status == 404 and body.startswith("error: ")


def test_slow_client_does_not_block_a_fast_one(fleet: dict[str, Any]) -> None:
    port, pub = fleet["port"], fleet["pub"]
    key = f"{KEYS.prefix}/bulk"
    slow = SseReader(port, f"/{key}", rcvbuf=4096, read=False)
    fast = SseReader(port, f"/{key}")
    try:
        publisher = pub.declare_publisher(key, encoding=JSON,
                                          congestion_control=zenoh.CongestionControl.BLOCK)
        pad = "x" * 8000
        n = 1500  # 12 MB: far more than the slow client's socket buffers and its queue together
        for i in range(n):
            publisher.put(json.dumps({"i": i, "pad": pad}).encode())
        # The fast client gets to the end (it may lose events under load, never the newest).
        fast.until(lambda ev: ev[1]["value"]["i"] == n - 1, timeout=10.0)
        # The slow one, once it reads, was told it lost events, and still ends with the newest.
        slow.start()
        slow.until(lambda ev: ev[1]["value"]["i"] == n - 1, timeout=10.0)
        assert any(c.startswith(": dropped ") for c in slow.comments), slow.comments[:3]
    finally:
        slow.close()
        fast.close()


def test_ctrl_c_stops_cleanly_with_a_stream_open(fleet: dict[str, Any]) -> None:
    port = free_port(socket.SOCK_STREAM)
    log = fleet["tmp"] / "dashboard-stop.log"
    proc = start_dashboard(fleet["ep"], port, log)
    reader = SseReader(port, f"/{KEYS.prefix}/**")
    try:
        proc.send_signal(2)  # SIGINT
        assert proc.wait(10.0) == 0, log.read_text()
        assert "dashboard: stopped" in log.read_text()
    finally:
        reader.close()
        stop_process(proc, 5.0)


# --------------------------------------------------------------------------- the parts alone


def test_rest_sample_shapes() -> None:
    assert rest_sample("k", b'{"a":1}', "application/json", None) == {
        "key": "k", "value": {"a": 1}, "encoding": "application/json", "timestamp": None}
    assert rest_sample("k", b'{"a":NaN}', "application/json", "t")["value"] == base64.b64encode(
        b'{"a":NaN}').decode()
    assert rest_sample("k", b"", "zenoh/bytes", None)["value"] is None
    assert rest_sample("k", b"\x01", "application/octet-stream", None)["value"] == "AQ=="


def test_hub_drops_the_oldest_for_a_full_stream() -> None:
    hub = Hub(loop=None, queue_events=3)  # type: ignore[arg-type]  # publish runs without the loop
    s = hub.open_stream(zenoh.KeyExpr(f"{KEYS.prefix}/**"))
    other = hub.open_stream(zenoh.KeyExpr(f"{KEYS.prefix}/formation"))
    for i in range(5):
        payload = json.dumps({"i": i}).encode()
        hub.publish("PUT", rest_sample(KEYS.state(1), payload, "application/json", None))
    assert s.dropped == 2 and hub.dropped == 2 and len(other.queue) == 0
    assert [json.loads(e.split(b"data: ")[1])["value"]["i"] for e in s.queue] == [2, 3, 4]
    assert [o["value"]["i"] for o in hub.snapshot(zenoh.KeyExpr(KEYS.state()))] == [4]


def test_parse_key_expr() -> None:
    expr = f"{KEYS.prefix}/vehicle/*/state"
    assert str(parse_key_expr(expr, KEYS.prefix)) == expr
    for bad in ("radswarm/*/detection", "x" * 2000, "a?b"):
        with pytest.raises(KeyExprError):
            parse_key_expr(bad, KEYS.prefix)


# --------------------------------------------------------------------------- replay


def _recording(run_dir: Path) -> list[dict[str, Any]]:
    """A small zenoh.jsonl as the recorder writes it: a token, states, a detection, damage."""
    t0 = 1765700000.0
    lines = [
        {"t": t0, "key": KEYS.alive("gcs"), "alive": True},
        *({"t": t0 + 0.5 * k, "key": KEYS.state(1),
           "payload": json.loads(encode(msgspec.structs.replace(STATE, t=float(k))))} for k in range(5)),
        {"t": t0 + 1.0, "key": KEYS.detection, "raw": "{brok", "error": "not JSON"},
        {"t": t0 + 2.5, "key": KEYS.alive("gcs"), "alive": False},
    ]
    run_dir.mkdir(parents=True, exist_ok=True)
    text = "\n".join(json.dumps(r) for r in lines)
    # Damage the replay skips and counts: a cut line, a line of another fleet, a line without t.
    text += '\n{"t": 1765700003.0, "key": "radswarm/dashte\n'
    text += json.dumps({"t": t0 + 3.0, "key": "radswarm/other/formation", "payload": {}}) + "\n"
    text += json.dumps({"key": KEYS.formation, "payload": {}}) + "\n"
    (run_dir / "zenoh.jsonl").write_text(text)
    return lines


@pytest.fixture(scope="module")
def replay(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("replay")
    lines = _recording(tmp / "run")
    port = free_port(socket.SOCK_STREAM)
    log = tmp / "replay.log"
    proc = subprocess.Popen([str(BIN / "gcs"), "dashboard", "--replay", str(tmp / "run"), "--speed", "10",
                             "--dashboard", f"127.0.0.1:{port}"],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)

    def up() -> bool:
        assert proc.poll() is None, log.read_text()
        try:
            return get(port, "/replay.json")[0] == 200
        except OSError:
            return False

    try:
        wait_for(up, 10.0, 0.05, "the replay to answer")
        yield {"port": port, "proc": proc, "log": log, "lines": lines}
    finally:
        stop_process(proc, 10.0)


def test_replay_counts_the_lines_it_skips(replay: dict[str, Any]) -> None:
    out = replay["log"].read_text()
    assert "warning: " in out and "3 line(s) skipped" in out and "Traceback" not in out
    assert "replaying" in out and "at 10x" in out
    info = json.loads(get(replay["port"], "/replay.json")[2])
    assert info["events"] == len(replay["lines"]) and info["skipped"] == 3
    assert info["duration"] == 2.5 and info["speed"] == 10.0 and info["fleet"] == FLEET


def test_replay_streams_the_rest_plugins_events_at_its_pace(replay: dict[str, Any]) -> None:
    reader = SseReader(replay["port"], f"/{KEYS.prefix}/**")
    try:
        got = [reader.next(5.0) for _ in replay["lines"]]
        assert [k for k, _ in got] == ["PUT"] * 7 + ["DELETE"]
        assert all(set(o) == FIELDS for _, o in got)
        assert got[1][1]["value"] == json.loads(encode(msgspec.structs.replace(STATE, t=0.0)))
        assert got[1][1]["encoding"] == "application/json"
        # The recorder's receive time as a Zenoh timestamp: the Unix seconds in the upper 32 bits.
        stamps = [int(o["timestamp"].split("/")[0]) / 2**32 for _, o in got]
        assert stamps == sorted(stamps) and abs(stamps[0] - 1765700000.0) < 1e-6
        broken = next(o for _, o in got if o["key"] == KEYS.detection)
        assert base64.b64decode(broken["value"]) == b"{brok"
    finally:
        reader.close()
    # A key expression filters; ?t= sends what came before at once, then the rest.
    reader = SseReader(replay["port"], f"/{KEYS.state(1)}?t=1.2&speed=1000")
    try:
        ts = [reader.next(5.0)[1]["value"]["t"] for _ in range(5)]
        assert ts == [0.0, 1.0, 2.0, 3.0, 4.0]
    finally:
        reader.close()


def test_replay_snapshot_at_a_time(replay: dict[str, Any]) -> None:
    samples = json.loads(get(replay["port"], f"/{KEYS.prefix}/**?t=1.2")[2])
    assert [s["key"] for s in samples] == [KEYS.alive("gcs"), KEYS.detection, KEYS.state(1)]
    assert samples[-1]["value"]["t"] == 2.0
    at_end = json.loads(get(replay["port"], f"/{KEYS.prefix}/**")[2])
    assert KEYS.alive("gcs") not in [s["key"] for s in at_end]  # its DELETE came last
    for bad in ("?t=-1", "?t=x", "?speed=0", "?speed=1e9", "?t=nan"):
        status, _, body = get(replay["port"], f"/{KEYS.prefix}/**{bad}")
        assert status == 400 and body.startswith("error: "), bad


@pytest.mark.parametrize(("setup", "args", "why"), [
    ("none", [], "no such run directory"),
    ("empty", [], "zenoh.jsonl: missing"),
    ("garbage", [], "no sample to replay (2 line(s) skipped)"),
    ("ok", ["--speed", "0"], "--speed 0: must be above 0"),
    ("ok", ["--connect", "tcp/127.0.0.1:1"], "drop --connect"),
    ("ok", ["--fleet", "nobody"], "no sample of fleet nobody"),
])
def test_bad_replays_are_one_error_line(tmp_path: Path, setup: str, args: list[str], why: str) -> None:
    run = tmp_path / "run"
    if setup != "none":
        run.mkdir()
    if setup == "garbage":
        (run / "zenoh.jsonl").write_text('not json\n{"t": 1, "key": "elsewhere"}\n')
    if setup == "ok":
        _recording(run)
    out = subprocess.run([str(BIN / "gcs"), "dashboard", "--replay", str(run), *args,
                          "--dashboard", f"127.0.0.1:{free_port(socket.SOCK_STREAM)}"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out
    assert out.stderr.startswith("error: ") and why in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
