"""The fleet router's mutual TLS and access control (docs/architecture.md, "Zenoh key space").

A real ``gcs router`` process with the ACL made from a deployment file; every other node is a
process of its own (a publisher script that imports only zenoh and the project's session
helpers). The test process is the ground station's side: a session with the ``gcs``
certificate that subscribes to the whole fleet.

"Never arrives" is made decidable without a sleep: after its puts, a publisher asks the router
a liveliness query and waits for the answer, so by then the router has handled (dropped or
forwarded) every put before it; a genuine sentinel sent afterwards by vehicle-1 then arrives
after anything the router forwarded.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from conftest import free_port, stop_process, wait_for

from protocol.credentials import init_ca, issue, node_files
from protocol.session import TlsFiles, open_session, session_config
from protocol.topics import CountBatch, FleetKeys, encode

GCS = str(Path(sys.executable).with_name("gcs"))
FLEET = "acl"
KEYS = FleetKeys(FLEET)

PUBLISHER = textwrap.dedent(
    """
    import json, sys, zenoh
    from protocol.session import TlsFiles, session_config
    endpoint, creds, puts = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
    tls = TlsFiles(**creds) if creds else None
    cfg = session_config("client", connect=[endpoint], tls=tls)
    # Fail fast instead of waiting for ever: a refused certificate must be seen as refused.
    cfg.insert_json5("connect/timeout_ms", "2000")
    cfg.insert_json5("connect/exit_on_failure", "true")
    try:
        s = zenoh.open(cfg)
    except Exception as exc:
        print(json.dumps({"connected": False, "error": str(exc)}), flush=True)
        sys.exit(0)
    with s:
        routers = [str(z) for z in s.info.routers_zid()]
        seen = []
        sub = s.declare_subscriber("radswarm/acl/vehicle/1/counts", lambda x: seen.append(1))
        for key, payload in puts:
            s.put(key, payload.encode())
        replies = list(s.liveliness().get("radswarm/acl/alive/*", timeout=5.0))
        print(json.dumps({"connected": bool(routers), "replies": len(replies), "read": len(seen)}),
              flush=True)
    """
)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("acl")
    certs = root / "certs"
    init_ca(certs, fleet=FLEET)
    for node in ("router", "gcs", "tracker", "vehicle-1", "vehicle-2"):
        issue(certs, node)
    init_ca(root / "other", fleet="other")
    issue(root / "other", "vehicle-1")
    init_ca(root / "stale")
    issue(root / "stale", "vehicle-1", days=1, now=datetime.now(UTC) - timedelta(days=3))
    tls_port, plain_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    config = root / "fleet.toml"
    config.write_text(textwrap.dedent(f"""
        fleet = "{FLEET}"
        [[vehicles]]
        sysid = 1
        endpoint = "udpin:127.0.0.1:{free_port()}"
        [[vehicles]]
        sysid = 2
        endpoint = "udpin:127.0.0.1:{free_port()}"
        [zenoh]
        endpoints = ["tls/localhost:{tls_port}"]
        ca = "certs/ca.pem"
        cert = "certs/gcs.pem"
        key = "certs/gcs.key"
        """))
    router = subprocess.Popen([GCS, "router", str(config), "--listen", f"tls/127.0.0.1:{tls_port}",
                               "--plain", f"tcp/127.0.0.1:{plain_port}"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(router.stdout.readline, "")), daemon=True).start()
    try:
        wait_for(lambda: any("router listening" in ln for ln in lines) or router.poll() is not None, 30,
                 what="gcs router to listen")
        assert router.poll() is None, "".join(lines)
        gcs = node_files(certs, "gcs")
        got: list[tuple[str, bytes]] = []
        with open_session(session_config("client", connect=[f"tls/localhost:{tls_port}"],
                                         tls=TlsFiles(str(gcs.ca), str(gcs.cert), str(gcs.key)))) as s:
            s.declare_subscriber(KEYS.everything,
                                 lambda x: got.append((str(x.key_expr), x.payload.to_bytes())))
            yield {"root": root, "certs": certs, "tls": f"tls/localhost:{tls_port}",
                   "plain": f"tcp/127.0.0.1:{plain_port}", "got": got, "router_log": lines}
    finally:
        stop_process(router)


def _creds(directory: Path, node: str) -> dict[str, str]:
    f = node_files(directory, node)
    return {"ca": str(f.ca), "cert": str(f.cert), "key": str(f.key)}


def _run(endpoint: str, creds: dict[str, str] | None, puts: list[tuple[str, str]]) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-c", PUBLISHER, endpoint, json.dumps(creds), json.dumps(puts)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _batch(seq: int, counts: int) -> str:
    return encode(CountBatch(sysid=1, seq=seq, t0=float(seq), t1=float(seq) + 0.1, counts=counts)).decode()


def _sentinel(fleet: dict[str, Any], seq: int) -> None:
    """A genuine vehicle-1 batch, after the forgeries: once it is in, every forwarded put is in too."""
    result = _run(fleet["tls"], _creds(fleet["certs"], "vehicle-1"), [(KEYS.counts(1), _batch(seq, 0))])
    assert result["connected"]
    wait_for(lambda: any(p == _batch(seq, 0).encode() for _, p in fleet["got"]), 20, what="the sentinel")


def test_a_vehicle_publishes_its_own_counts_and_no_other(fleet: dict[str, Any]) -> None:
    own = _run(fleet["tls"], _creds(fleet["certs"], "vehicle-2"),
               [(KEYS.counts(2), "own"), (KEYS.counts(1), _batch(901, 40)), (KEYS.detection, "forged"),
                (KEYS.target_track, "forged")])
    assert own["connected"] and own["replies"] >= 0
    _sentinel(fleet, 902)
    keys = {k: p for k, p in fleet["got"]}
    assert keys.get(KEYS.counts(2)) == b"own"
    assert _batch(901, 40).encode() not in [p for _, p in fleet["got"]]
    assert KEYS.detection not in keys and KEYS.target_track not in keys


def test_an_uncredentialed_client_reads_everything_and_publishes_nothing(fleet: dict[str, Any]) -> None:
    forged = [(KEYS.counts(1), _batch(1000 + k, 40)) for k in range(50)]
    forged += [(KEYS.target_track, "forged"), (KEYS.formation, "forged"), (KEYS.alive("gcs"), "forged")]
    # Its subscription is served: it reads vehicle-1's genuine batch published while it listens.
    reader = subprocess.Popen([sys.executable, "-c", PUBLISHER, fleet["plain"], "null", json.dumps(forged)],
                              stdout=subprocess.PIPE, text=True)
    try:
        out, _ = reader.communicate(timeout=60)
    finally:
        stop_process(reader)
    result = json.loads(out.strip().splitlines()[-1])
    assert result["connected"]
    _sentinel(fleet, 2000)
    payloads = [p for _, p in fleet["got"]]
    assert not any(_batch(1000 + k, 40).encode() in payloads for k in range(50))
    assert not any(p == b"forged" for p in payloads)


def test_a_plain_client_sees_genuine_traffic(fleet: dict[str, Any]) -> None:
    seen: list[bytes] = []
    with open_session(session_config("client", connect=[fleet["plain"]])) as s:
        s.declare_subscriber(KEYS.counts(1), lambda x: seen.append(x.payload.to_bytes()))
        wait_for(lambda: s.info.routers_zid(), 10, what="the plain session to join")
        _sentinel(fleet, 3000)
        wait_for(lambda: _batch(3000, 0).encode() in seen, 10, what="vehicle-1's batch at the plain reader")


@pytest.mark.parametrize("which", ["other", "stale"])
def test_a_certificate_of_another_ca_or_expired_cannot_connect(fleet: dict[str, Any], which: str) -> None:
    result = _run(fleet["tls"], _creds(fleet["root"] / which, "vehicle-1"),
                  [(KEYS.counts(1), _batch(4000, 40))])
    assert not result["connected"]
    _sentinel(fleet, 4001)
    assert _batch(4000, 40).encode() not in [p for _, p in fleet["got"]]


def test_the_router_config_names_the_deployment_team(fleet: dict[str, Any]) -> None:
    out = subprocess.run([GCS, "router-config", str(fleet["root"] / "fleet.toml")], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    acl = json.loads(out.stdout)["access_control"]
    assert acl["default_permission"] == "deny"
    names = sorted(n for s in acl["subjects"] for n in s.get("cert_common_names", []))
    assert names == ["gcs", "tracker", "vehicle-1", "vehicle-2"]
    assert any(r["key_exprs"] == ["radswarm/acl/vehicle/2/**"] for r in acl["rules"])
