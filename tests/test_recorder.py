"""gcs/service/recorder.py over real Zenoh: a router session, a publisher and the recorder's session."""

from __future__ import annotations

import json
import socket
import threading
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, wait_for

from gcs.rundir import ZENOH_LOG, tlog_name
from gcs.service.recorder import Recorder, TlogWriter
from protocol.session import open_session, session_config
from protocol.topics import (
    CountBatch,
    Detection,
    FleetKeys,
    Formation,
    TargetTrack,
    VehicleState,
    encode,
    payload_kind,
)

FLEET = "rec"


@pytest.fixture
def endpoint():
    ep = f"tcp/127.0.0.1:{free_port(kind=socket.SOCK_STREAM)}"
    with open_session(session_config("router", connect=(), listen=(ep,))):
        yield ep


def read_lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_bytes().splitlines()]


def test_payload_kind_by_key() -> None:
    keys = FleetKeys(FLEET)
    assert payload_kind(keys.counts(3), FLEET) is CountBatch
    assert payload_kind(keys.state(12), FLEET) is VehicleState
    assert payload_kind(keys.target_track, FLEET) is TargetTrack
    assert payload_kind(keys.formation, FLEET) is Formation
    assert payload_kind(keys.detection, FLEET) is Detection
    assert payload_kind(keys.prefix + "/vehicle/x/state", FLEET) is None
    assert payload_kind("radswarm/other/formation", FLEET) is None


@pytest.mark.timeout(60)
def test_recorder_captures_every_key_type_liveliness_and_malformed_payloads(endpoint, tmp_path) -> None:
    keys = FleetKeys(FLEET)
    good = {
        keys.counts(2): encode(CountBatch(sysid=2, seq=4, t0=1.0, t1=1.1, counts=7)),
        keys.state(2): encode(VehicleState(t=1.0, sysid=2, pos_enu=(1.0, 2.0, 3.0), phi=0.25)),
        keys.target_track: encode(TargetTrack(t=1.0, pos_enu=(4.0, -1.0, 0.0), vel_enu=(1.0, 0.0, 0.0))),
        keys.formation: encode(Formation(t=1.0, sysids=[2], goals_enu=[(1.0, 1.0, 1.0)], weights=[1.0],
                                         status="solved", pmd_bound=0.02)),
        keys.detection: encode(Detection(t=1.0, elapsed_s=1.0, deadline_s=50.0, statistic=0.5,
                                         threshold=2.0)),
        # An unknown key under the prefix with a JSON object is kept as is.
        keys.prefix + "/extra/note": b'{"v": 1, "text": "hello", "future_field": [1, 2]}',
    }
    bad = {
        keys.state(3): b"{broken",
        keys.counts(3): b'{"v": 1, "counts": -5}',
        keys.counts(4): b"[1, 2, 3]",
        keys.state(4): b'\xff\xfe{"v": 1}',
    }
    other_fleet = FleetKeys("someone-else").formation
    log_path = tmp_path / "run" / ZENOH_LOG

    with open_session(session_config("client", connect=(endpoint,))) as pub_s, \
            open_session(session_config("client", connect=(endpoint,))) as rec_s:
        early = pub_s.liveliness().declare_token(keys.alive("sitl"))
        with Recorder(rec_s, FLEET, tmp_path / "run") as rec:
            # The token declared before the recorder comes from liveliness history.
            wait_for(lambda: any(r.get("alive") for r in read_lines(log_path)), 10, what="early token")
            late = pub_s.liveliness().declare_token(keys.alive("gcs"))
            pubs = {key: pub_s.declare_publisher(key) for key in [*good, *bad, other_fleet]}
            for key, pub in pubs.items():
                if key != other_fleet:
                    wait_for(lambda pub=pub: pub.matching_status.matching, 10, what=f"recorder on {key}")
            pubs[other_fleet].put(encode(Formation(t=9.0)))
            for key, data in {**good, **bad}.items():
                pubs[key].put(data)
            pub_s.delete(keys.formation)
            wait_for(lambda: rec.stats.samples == len(good) and rec.stats.malformed == len(bad)
                     and rec.stats.deleted == 1, 10, what="every sample recorded")
            late.undeclare()
            wait_for(lambda: rec.stats.liveliness == 3, 10, what="token appear/disappear")
            stats = rec.stats
        assert rec.closed
        early.undeclare()

    lines = read_lines(log_path)
    assert all(isinstance(r["t"], float) and r["t"] > 1e9 for r in lines)
    assert not any(r["key"].startswith("radswarm/someone-else") for r in lines)
    payloads = {r["key"]: r["payload"] for r in lines if "payload" in r}
    assert payloads == {key: json.loads(data) for key, data in good.items()}
    errors = {r["key"]: r for r in lines if "error" in r}
    assert set(errors) == set(bad)
    assert errors[keys.state(3)]["raw"] == "{broken"
    assert ">= 0" in errors[keys.counts(3)]["error"]
    assert "JSON list" in errors[keys.counts(4)]["error"]
    assert errors[keys.state(4)]["raw"].endswith('{"v": 1}')
    assert [r["key"] for r in lines if r.get("deleted")] == [keys.formation]
    live = [(r["key"], r["alive"]) for r in lines if "alive" in r]
    assert live == [(keys.alive("sitl"), True), (keys.alive("gcs"), True), (keys.alive("gcs"), False)]
    assert stats.write_failures == 0


@pytest.mark.timeout(30)
def test_recorder_appends_and_stops_writing_after_close(endpoint, tmp_path) -> None:
    keys = FleetKeys(FLEET)
    log_path = tmp_path / ZENOH_LOG
    log_path.write_bytes(b'{"t": 1.0, "key": "earlier", "payload": {}}\n')
    with open_session(session_config("client", connect=(endpoint,))) as s:
        pub = s.declare_publisher(keys.target_track)
        rec = Recorder(s, FLEET, tmp_path)
        wait_for(lambda: pub.matching_status.matching, 10, what="recorder subscribed")
        pub.put(encode(TargetTrack(t=1.0)))
        wait_for(lambda: rec.stats.samples == 1, 10, what="one sample")
        rec.close()
        rec.close()
        # A second subscriber in the same session sees the next sample when the recorder would have.
        seen: list[object] = []
        s.declare_subscriber(keys.target_track, seen.append)
        wait_for(lambda: pub.matching_status.matching, 10, what="witness subscribed")
        pub.put(encode(TargetTrack(t=2.0)))
        wait_for(lambda: seen, 10, what="witness got the sample")
    lines = read_lines(log_path)
    assert [r["key"] for r in lines] == ["earlier", keys.target_track]
    assert rec.stats.samples == 1


def test_bad_fleet_name_is_refused_before_anything_is_opened(tmp_path) -> None:
    with pytest.raises(ValueError, match="fleet name"):
        Recorder(None, "bad/fleet", tmp_path)  # type: ignore[arg-type]
    assert not (tmp_path / ZENOH_LOG).exists()


@pytest.mark.timeout(30)
def test_tlog_writer_records_udp_traffic_that_pymavlink_reads_back(tmp_path) -> None:
    from pymavlink import mavutil

    from protocol.mavlink import connect, mavlink

    port = free_port()
    rx = connect(f"udpin:127.0.0.1:{port}")
    tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7, source_component=1)
    # Signed packets carry a 13-byte trailer the tlog must keep and the reader must skip.
    tx.setup_signing(bytes(range(32)), sign_outgoing=True)
    clock = iter(1_765_700_000.0 + 0.5 * k for k in range(1000))
    path = tmp_path / tlog_name(7)
    sent = [(k, -1.0 - k) for k in range(20)]
    got: list[object] = []
    try:
        with TlogWriter(path, clock=lambda: next(clock)) as tlog:
            def pump() -> bool:
                if len(got) < len(sent):
                    tx.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
                msg = rx.recv_match(blocking=False)
                while msg is not None:
                    tlog.write(msg)
                    if msg.get_type() == "HEARTBEAT" and len(got) < len(sent):
                        k, z = sent[len(got)]
                        tx.mav.local_position_ned_send(k, 1.0, 2.0, z, 0.0, 0.0, 0.0)
                    elif msg.get_type() == "LOCAL_POSITION_NED":
                        got.append(msg)
                    msg = rx.recv_match(blocking=False)
                return len(got) == len(sent)

            wait_for(pump, 10, interval=0.02, what="positions over UDP")
            written = tlog.messages
        tlog.write(got[0])
        assert tlog.messages == written
    finally:
        rx.close()
        tx.close()
    log = mavutil.mavlink_connection(str(path))
    back = []
    times = []
    while (m := log.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"])) is not None:
        times.append(m._timestamp)
        if m.get_type() == "LOCAL_POSITION_NED":
            signed = bool(m.get_msgbuf()[2] & mavlink.MAVLINK_IFLAG_SIGNED)
            back.append((m.time_boot_ms, m.z, m.get_srcSystem(), signed))
    log.close()
    assert len(times) == written
    assert times == sorted(times) and times[0] == pytest.approx(1_765_700_000.0, abs=1e-5)
    assert [(t, z) for t, z, _, _ in back][:len(sent)] == [(k, pytest.approx(z)) for k, z in sent]
    assert all(src == 7 and signed for _, _, src, signed in back)


@pytest.mark.timeout(60)
def test_concurrent_publishers_give_whole_lines_and_lose_nothing(endpoint, tmp_path) -> None:
    keys = FleetKeys(FLEET)
    per_publisher = 300
    with open_session(session_config("client", connect=(endpoint,))) as a, \
            open_session(session_config("client", connect=(endpoint,))) as b, \
            open_session(session_config("client", connect=(endpoint,))) as rec_s, \
            Recorder(rec_s, FLEET, tmp_path) as rec:
        # BLOCK: the default congestion control may drop samples of a burst before they reach the recorder.
        pubs = [s.declare_publisher(keys.state(k + 1), congestion_control=zenoh.CongestionControl.BLOCK)
                for k, s in enumerate((a, b))]
        for pub in pubs:
            wait_for(lambda pub=pub: pub.matching_status.matching, 10, what="recorder subscribed")

        def burst(k: int) -> None:
            for n in range(per_publisher):
                pubs[k].put(encode(VehicleState(t=float(n), sysid=k + 1, mode="x" * (n % 50))))

        threads = [threading.Thread(target=burst, args=(k,)) for k in range(2)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        wait_for(lambda: rec.stats.samples == 2 * per_publisher, 20, what="every sample recorded")
    lines = read_lines(tmp_path / ZENOH_LOG)
    for k in (1, 2):
        assert [r["payload"]["t"] for r in lines if r["key"] == keys.state(k)] == [
            float(n) for n in range(per_publisher)]
