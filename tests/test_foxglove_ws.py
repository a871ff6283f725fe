"""``gcs dashboard --foxglove``: a real router, a real publisher, a real Foxglove WebSocket client.

The client is aiohttp's WebSocket client (aiohttp is already a dependency of the dashboard): it
asks for the subprotocol ``foxglove.sdk.v1`` and speaks the protocol's JSON control messages and
binary message frames itself, as Foxglove does. Channels and schemas must be those of
``telemetry.mcap`` (docs/architecture.md, "Processes and packages").
"""

from __future__ import annotations

import asyncio
import json
import re
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import msgspec
import pytest
import zenoh
from conftest import free_port, stop_process, wait_for

from gcs.dashboard.foxglove_ws import SUBPROTOCOL, FoxgloveBridge, FoxgloveSettings
from gcs.report.foxglove_scene import LIVELINESS_SCHEMA, SCENE_TOPIC, TF_TOPIC, payload_schema
from protocol.session import open_session, session_config
from protocol.topics import FleetKeys, Formation, TargetTrack, VehicleState, encode
from protocol.world import load_scenario

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parent.parent
FLEET = "foxtest"
KEYS = FleetKeys(FLEET)
JSON = zenoh.Encoding.APPLICATION_JSON
TIMEOUT_S = 10.0
STATE = VehicleState(t=1.5, sysid=1, pos_enu=(1.0, 2.0, 3.0), yaw_enu=0.5, armed=True, mode="OFFBOARD",
                     link_up=True, goal_enu=(0.5, 0.5, 1.0))


class FoxgloveClient:
    """A Foxglove WebSocket client: the handshake, the channels advertised, subscriptions, message frames."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}  # by topic
        self.control: list[dict[str, Any]] = []
        self.frames: list[tuple[int, int, bytes]] = []  # (subscription id, log time ns, payload)
        self.resubscribed = 0
        self._next_sub = 1
        self._subs: dict[int, int] = {}  # subscription id -> channel id
        self._refused: list[int] = []

    async def pump(self, until: Any, timeout: float = TIMEOUT_S, poke: Any = None) -> Any:
        """Read messages until ``until()`` is truthy; ``poke()`` (a publish) runs between reads."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not (value := until()):
            if loop.time() > deadline:
                pytest.fail(f"timed out after {timeout} s; control messages: {self.control[-5:]}")
            if poke is not None:
                poke()
            try:
                msg = await self.ws.receive(timeout=0.05 if poke is not None else deadline - loop.time())
            except TimeoutError:
                continue
            self._take(msg)
            while self._refused:
                await self._send_subscribe(self._refused.pop())
                self.resubscribed += 1
        return value

    def _take(self, msg: aiohttp.WSMessage) -> None:
        if msg.type == aiohttp.WSMsgType.TEXT:
            obj = json.loads(msg.data)
            self.control.append(obj)
            if obj["op"] == "serverInfo":
                self.server_info = obj
            elif obj["op"] == "advertise":
                for ch in obj["channels"]:
                    self.channels[ch["topic"]] = ch
            elif obj["op"] == "status" and (m := re.fullmatch(r"Unknown channel ID: (\d+)", obj["message"])):
                # The SDK sends an advertise before it records the channel as advertised: a
                # subscription that follows at once can be refused. Foxglove subscribes again
                # at its next advertise; this client does at once.
                self._refused += [sub for sub, ch in self._subs.items() if ch == int(m.group(1))]
            elif obj["op"] == "unadvertise":
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in obj["channelIds"]}
        elif msg.type == aiohttp.WSMsgType.BINARY:
            op, sub, t_ns = struct.unpack_from("<BIQ", msg.data)
            if op == 0x01:  # message data
                self.frames.append((sub, t_ns, bytes(msg.data[13:])))
        else:
            pytest.fail(f"the server closed the connection: {msg}")

    async def subscribe(self, topic: str) -> int:
        sub, self._next_sub = self._next_sub, self._next_sub + 1
        self._subs[sub] = self.channels[topic]["id"]
        await self._send_subscribe(sub)
        return sub

    async def _send_subscribe(self, sub: int) -> None:
        await self.ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub, "channelId": self._subs[sub]}]}))

    def payloads(self, sub: int) -> list[bytes]:
        return [p for s, _, p in self.frames if s == sub]


async def connect(port: int, session: aiohttp.ClientSession) -> FoxgloveClient:
    ws = await session.ws_connect(f"ws://127.0.0.1:{port}/", protocols=(SUBPROTOCOL,),
                                  timeout=aiohttp.ClientWSTimeout(ws_close=TIMEOUT_S))
    assert ws.protocol == SUBPROTOCOL
    client = FoxgloveClient(ws)
    await client.pump(lambda: client.server_info is not None and TF_TOPIC in client.channels)
    return client


@pytest.fixture(scope="module")
def fleet() -> Iterator[dict[str, Any]]:
    """A router, a publisher, and the bridge in this process on a free port."""
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with open_session(session_config("router", connect=(), listen=(zenoh_ep,))), \
            open_session(session_config("client", connect=(zenoh_ep,))) as pub:
        bridge = FoxgloveBridge(FoxgloveSettings(fleet=FLEET, connect=(zenoh_ep,), port=0,
                                                 scenario=load_scenario("paper")))
        bridge.start()
        try:
            yield {"pub": pub, "bridge": bridge, "ep": zenoh_ep}
        finally:
            bridge.stop()


def run(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 60.0))


def test_handshake_advertise_subscribe_and_one_message(fleet: dict[str, Any]) -> None:
    pub, bridge = fleet["pub"], fleet["bridge"]
    key = KEYS.state(1)
    payload = encode(STATE)

    async def main() -> None:
        async with aiohttp.ClientSession() as http:
            client = await connect(bridge.address[1], http)
            info = client.server_info
            assert info is not None and info["op"] == "serverInfo" and FLEET in info["name"]
            assert info["capabilities"] == []  # read-only: no client publishing, services or parameters
            assert client.channels[TF_TOPIC]["schemaName"] == "foxglove.FrameTransforms"
            assert client.channels[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"

            # The key's channel is advertised at its first sample.
            await client.pump(lambda: key in client.channels,
                              poke=lambda: pub.put(key, payload, encoding=JSON))
            ch = client.channels[key]
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
                "json", "radswarm.VehicleState", "jsonschema")
            assert json.loads(ch["schema"]) == json.loads(json.dumps(payload_schema(VehicleState)))

            sub, tf = await client.subscribe(key), await client.subscribe(TF_TOPIC)
            await client.pump(lambda: client.payloads(sub) and client.payloads(tf),
                              poke=lambda: pub.put(key, payload, encoding=JSON))
            assert client.payloads(sub)[0] == payload  # the sample's payload, as published
            assert b"uav1" in client.payloads(tf)[0] and b"map" in client.payloads(tf)[0]
            _, t_ns, _ = next(f for f in client.frames if f[0] == sub)
            assert abs(t_ns / 1e9 - time.time()) < 60.0  # log time: receive time, epoch ns
            await client.ws.close()

    run(main())


def test_malformed_payloads_are_left_out(fleet: dict[str, Any]) -> None:
    pub, bridge = fleet["pub"], fleet["bridge"]
    key = KEYS.target_track
    good = encode(TargetTrack(t=2.0, pos_enu=(4.0, 5.0, 0.0)))

    async def main() -> None:
        async with aiohttp.ClientSession() as http:
            client = await connect(bridge.address[1], http)
            await client.pump(lambda: key in client.channels, poke=lambda: pub.put(key, good, encoding=JSON))
            sub = await client.subscribe(key)
            skipped = bridge.skipped

            def bad_then_good() -> None:
                pub.put(key, b'{"v":1,"t":"not a number"}', encoding=JSON)
                pub.put(key, b"\xff not json", encoding=JSON)
                pub.put(key, good, encoding=JSON)

            await client.pump(lambda: client.payloads(sub) and bridge.skipped >= skipped + 2,
                              poke=bad_then_good)
            # The bad samples were refused and none of them reached the channel.
            assert set(client.payloads(sub)) == {good}
            await client.ws.close()

    run(main())


def test_liveliness_and_unknown_keys(fleet: dict[str, Any]) -> None:
    pub, bridge = fleet["pub"], fleet["bridge"]
    alive = KEYS.alive("vehicle-9")
    other = f"{KEYS.prefix}/extra/notes"

    async def main() -> None:
        async with aiohttp.ClientSession() as http:
            client = await connect(bridge.address[1], http)
            token = pub.liveliness().declare_token(alive)
            await client.pump(lambda: alive in client.channels)
            assert json.loads(client.channels[alive]["schema"]) == LIVELINESS_SCHEMA
            sub = await client.subscribe(alive)
            # The drop is sent once: only to a subscription the server already holds.
            await client.pump(lambda: bridge.subscriptions[alive] > 0, poke=lambda: None)
            token.undeclare()
            await client.pump(lambda: client.payloads(sub))
            assert json.loads(client.payloads(sub)[0]) == {"alive": False}

            await client.pump(lambda: other in client.channels,
                              poke=lambda: pub.put(other, b'{"note": "hi"}', encoding=JSON))
            assert client.channels[other]["encoding"] == "json" and client.channels[other]["schema"] == ""
            await client.ws.close()

    run(main())
    wait_for(lambda: bridge.subscriptions[alive] == 0, TIMEOUT_S, what="closed client unsubscribed")


def test_a_late_client_gets_the_whole_scene(fleet: dict[str, Any]) -> None:
    pub, bridge = fleet["pub"], fleet["bridge"]
    formation = Formation(t=3.0, sysids=[1, 2], goals_enu=[(0.0, 0.0, 1.0), (1.5, 0.0, 1.0)])

    async def main() -> None:
        async with aiohttp.ClientSession() as http:
            first = await connect(bridge.address[1], http)
            await first.pump(lambda: KEYS.formation in first.channels and KEYS.state(2) in first.channels,
                             poke=lambda: (pub.put(KEYS.formation, encode(formation), encoding=JSON),
                                           pub.put(KEYS.state(2), encode(msgspec.structs.replace(
                                               STATE, sysid=2)), encoding=JSON)))
            await first.ws.close()
            # Nothing more is published: the scene comes from the subscription alone.
            late = await connect(bridge.address[1], http)
            sub = await late.subscribe(SCENE_TOPIC)
            # Samples still in flight may add partial updates; the whole scene is the one with the obstacles.
            scene = await late.pump(lambda: next((p for p in late.payloads(sub) if b"obstacle/0" in p), None))
            # protobuf: the entity ids are there as bytes
            for entity in (b"obstacle/0", b"vehicle/2", b"formation", b"goal 2"):
                assert entity in scene, entity
            await late.ws.close()

    run(main())


# --------------------------------------------------------------------------- the command line


def _dashboard(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "gcs"), "dashboard", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(("args", "why"), [
    (["--foxglove", "abc"], "--foxglove 'abc': expected PORT, HOST:PORT or off"),
    (["--foxglove", "70000"], "--foxglove '70000': expected"),
    (["--foxglove", "127.0.0.1:"], "expected PORT, HOST:PORT"),
    (["--dashboard", "off"], "nothing to serve"),
])
def test_bad_foxglove_values_exit_2(args: list[str], why: str) -> None:
    out = _dashboard(*args)
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.startswith("error: ") and why in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_a_taken_port_is_a_clear_error(fleet: dict[str, Any]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        out = _dashboard("--connect", fleet["ep"], "--fleet", FLEET, "--dashboard", "off",
                         "--foxglove", str(port))
    assert out.returncode == 2, out.stdout + out.stderr
    assert re.match(rf"error: cannot serve Foxglove on {port}: .*[Aa]ddress already in use", out.stderr), \
        out.stderr


def test_gcs_dashboard_foxglove_serves_live(fleet: dict[str, Any], tmp_path: Path) -> None:
    pub = fleet["pub"]
    log = tmp_path / "dashboard.log"
    http_port = free_port(socket.SOCK_STREAM)
    proc = subprocess.Popen([str(BIN / "gcs"), "dashboard", "--config", str(ROOT / "configs" / "sim.toml"),
                             "--connect", fleet["ep"], "--fleet", FLEET, "--dashboard",
                             f"127.0.0.1:{http_port}", "--foxglove", "0"],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)
    try:
        def printed() -> re.Match[str] | None:
            assert proc.poll() is None, log.read_text()
            text = log.read_text()
            return re.search(r"foxglove: ws://127\.0\.0\.1:(\d+)/ \(foxglove\.sdk\.v1\)", text) \
                if "dashboard: http://" in text else None

        port = int(wait_for(printed, TIMEOUT_S, 0.05, "the dashboard's URLs").group(1))  # type: ignore[union-attr]
        key = KEYS.detection

        async def main() -> None:
            async with aiohttp.ClientSession() as http:
                client = await connect(port, http)
                sub = await client.subscribe(SCENE_TOPIC)
                # The config's scenario: its obstacles are in the scene.
                await client.pump(lambda: any(b"obstacle/0" in p for p in client.payloads(sub)))
                payload = b'{"v":1,"t":1.0,"elapsed_s":0.5,"deadline_s":50.0,"statistic":0.0,' \
                          b'"pfa_bound":1.0,"pmd_bound":1.0}'
                await client.pump(lambda: key in client.channels, poke=lambda: pub.put(key, payload,
                                                                                      encoding=JSON))
                assert client.channels[key]["schemaName"] == "radswarm.Detection"
                det = await client.subscribe(key)
                await client.pump(lambda: client.payloads(det),
                                  poke=lambda: pub.put(key, payload, encoding=JSON))
                assert client.payloads(det)[0] == payload
                await client.ws.close()

        run(main())
        proc.send_signal(2)  # SIGINT
        assert proc.wait(TIMEOUT_S) == 0, log.read_text()
        assert "dashboard: stopped" in log.read_text()
    finally:
        stop_process(proc, 5.0)
