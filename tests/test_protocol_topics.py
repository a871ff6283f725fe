"""protocol/topics.py: key space, payload codecs, and real Zenoh sessions across two processes."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading

import pytest
import zenoh
from conftest import free_port, wait_for
from hypothesis import given
from hypothesis import strategies as st

from protocol.session import open_session, safe_handler, session_config
from protocol.topics import (
    CountBatch,
    DecodeError,
    Detection,
    FleetKeys,
    Formation,
    TargetTrack,
    VehicleState,
    decode,
    encode,
)

f = st.floats(-1e6, 1e6, allow_nan=False)
vec = st.tuples(f, f, f)
sysid = st.integers(1, 255)

count_batches = st.builds(
    lambda s, seq, t0, dt, n, chi: CountBatch(sysid=s, seq=seq, t0=t0, t1=t0 + dt, counts=n,
                                              cross_section_m2=chi),
    sysid, st.integers(0, 2**40), st.floats(0, 1e9), st.floats(0, 10), st.integers(0, 10**6),
    st.floats(1e-9, 1.0),
)
tracks = st.builds(TargetTrack, t=f, pos_enu=vec, vel_enu=vec)
states = st.builds(VehicleState, t=f, sysid=sysid, pos_enu=vec, vel_enu=vec, yaw_enu=f, armed=st.booleans(),
                   mode=st.text(max_size=20), link_up=st.booleans(), in_formation=st.booleans(),
                   goal_enu=st.one_of(st.none(), vec))
formations = st.integers(0, 6).flatmap(
    lambda n: st.builds(Formation, t=f, sysids=st.lists(sysid, min_size=n, max_size=n),
                        goals_enu=st.lists(vec, min_size=n, max_size=n),
                        weights=st.lists(f, min_size=n, max_size=n), status=st.text(max_size=10),
                        solve_ms=st.floats(0, 100), pmd_bound=st.one_of(st.none(), st.floats(0, 1))))
detections = st.builds(Detection, t=f, elapsed_s=f, deadline_s=f, statistic=f, threshold=f,
                       pfa_bound=st.floats(0, 1), pmd_bound=st.floats(0, 1),
                       decision=st.sampled_from(["pending", "radioactive", "not_radioactive"]),
                       decided_at_s=st.one_of(st.none(), f), gaps=st.integers(0, 100))


@given(st.one_of(count_batches, tracks, states, formations, detections))
def test_payload_round_trip(payload) -> None:
    data = encode(payload)
    assert b'"v":1' in data
    assert decode(data, type(payload)) == payload


@pytest.mark.parametrize(
    ("data", "kind", "reason"),
    [
        (b"not json", TargetTrack, "no version field"),
        (b"[1, 2, 3]", TargetTrack, "no version field"),
        (b'{"t": 1}', TargetTrack, "no version field"),
        (b'{"v": 2, "t": 1}', TargetTrack, "unknown version v=2"),
        (b'{"v": "1"}', TargetTrack, "no version field"),
        (b'{"v": 1, "pos_enu": [1, 2]}', TargetTrack, "length 3"),
        (b'{"v": 1, "pos_enu": ["a", 2, 3]}', TargetTrack, "Expected `float`"),
        (b'{"v": 1, "t": null}', TargetTrack, "Expected `float`"),
        (b'{"v": 1, "sysid": 0}', CountBatch, ">= 1"),
        (b'{"v": 1, "sysid": 256}', VehicleState, "<= 255"),
        (b'{"v": 1, "counts": -1}', CountBatch, ">= 0"),
        (b'{"v": 1, "t0": 5, "t1": 4}', CountBatch, "before t0"),
        (b'{"v": 1, "cross_section_m2": 0}', CountBatch, "> 0"),
        (b'{"v": 1, "sysids": [1], "goals_enu": []}', Formation, "same length"),
        (b'{"v": 1, "decision": "maybe"}', Detection, "maybe"),
        (b'{"v": 1, "t": 1e999}', TargetTrack, "out of range"),
        (b"\xff\xfe", Detection, "no version field"),
    ],
)
def test_bad_payloads_give_a_decode_error_value(data: bytes, kind: type, reason: str) -> None:
    result = decode(data, kind)
    assert isinstance(result, DecodeError), result
    assert reason in result.reason
    assert kind.__name__ in str(result)


def test_unknown_fields_are_ignored_for_forward_compatibility() -> None:
    assert decode(b'{"v": 1, "t": 2.0, "new_field": 3}', TargetTrack) == TargetTrack(t=2.0)


def test_non_finite_payloads_cannot_be_built() -> None:
    with pytest.raises(ValueError, match="finite"):
        TargetTrack(t=float("nan"))
    with pytest.raises(ValueError, match="before"):
        CountBatch(t0=2.0, t1=1.0)


def test_keys() -> None:
    k = FleetKeys("alpha-1")
    assert k.counts(3) == "radswarm/alpha-1/vehicle/3/counts"
    assert k.counts() == "radswarm/alpha-1/vehicle/*/counts"
    assert k.state(2) == "radswarm/alpha-1/vehicle/2/state"
    assert k.target_track == "radswarm/alpha-1/target/track"
    assert k.formation == "radswarm/alpha-1/formation"
    assert k.detection == "radswarm/alpha-1/detection"
    assert k.alive("gcs") == "radswarm/alpha-1/alive/gcs"
    assert FleetKeys.sysid_of(k.counts(17)) == 17
    assert FleetKeys.sysid_of(k.formation) is None
    for bad in ("", "a/b", "a b", "*", "x$"):
        with pytest.raises(ValueError, match="fleet name"):
            FleetKeys(bad)
    with pytest.raises(ValueError, match="node name"):
        k.alive("a/b")


def test_session_config_validation() -> None:
    with pytest.raises(ValueError, match="mode"):
        session_config("server")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="endpoint"):
        session_config("client", connect=("127.0.0.1:7447",))
    cfg = session_config("router", connect=(), listen=("tcp/127.0.0.1:7447",))
    assert '"router"' in cfg.get_json("mode")
    assert "false" in cfg.get_json("scouting/multicast/enabled")


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port(kind=__import__('socket').SOCK_STREAM)}"
    with open_session(session_config("router", connect=(), listen=(endpoint,))) as session:
        yield endpoint, session


@pytest.mark.timeout(60)
def test_safe_handler_never_raises_into_zenoh(router) -> None:
    endpoint, _ = router
    errors: list[tuple[str, object]] = []
    good: list[TargetTrack] = []

    def on_payload(key: str, track: TargetTrack) -> None:
        if track.t < 0:
            raise RuntimeError("handler bug")
        good.append(track)

    with open_session(session_config("client", connect=(endpoint,))) as a, \
            open_session(session_config("client", connect=(endpoint,))) as b:
        keys = FleetKeys("t")
        b.declare_subscriber(keys.target_track,
                             safe_handler(TargetTrack, on_payload, lambda k, e: errors.append((k, e))))
        pub = a.declare_publisher(keys.target_track)
        wait_for(lambda: pub.matching_status.matching, 10, what="subscriber match")
        pub.put(b"{broken")
        pub.put(encode(TargetTrack(t=-1.0)))
        pub.put(encode(TargetTrack(t=1.0)))
        wait_for(lambda: len(good) == 1 and len(errors) == 2, 10, what="samples")
    assert isinstance(errors[0][1], DecodeError)
    assert isinstance(errors[1][1], RuntimeError)
    assert errors[0][0] == keys.target_track


ECHO_NODE = textwrap.dedent(
    """
    import sys, threading
    from protocol.session import open_session, session_config
    from protocol.topics import *
    endpoint, fleet = sys.argv[1], sys.argv[2]
    keys = FleetKeys(fleet)
    kinds = {"counts": CountBatch, "state": VehicleState, "track": TargetTrack,
             "formation": Formation, "detection": Detection}
    done = threading.Event()
    with open_session(session_config("client", connect=(endpoint,))) as s:
        token = s.liveliness().declare_token(keys.alive("echo"))
        pub = s.declare_publisher(keys.prefix + "/echo")
        def on_sample(sample):
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if name == "quit":
                done.set()
                return
            result = decode(sample.payload.to_bytes(), kinds[name])
            reply = encode(result) if not isinstance(result, DecodeError) else str(result).encode()
            pub.put(reply, attachment=name.encode())
        s.declare_subscriber(keys.prefix + "/request/*", on_sample)
        print("ready", flush=True)
        done.wait(30)
    """
)


@pytest.mark.timeout(90)
def test_two_processes_exchange_every_payload_type_through_the_embedded_router(router) -> None:
    endpoint, router_session = router
    keys = FleetKeys("xproc")
    payloads = {
        "counts": CountBatch(sysid=2, seq=7, t0=10.0, t1=10.1, counts=3),
        "state": VehicleState(t=1.5, sysid=3, pos_enu=(1.0, 2.0, 3.0), armed=True, mode="OFFBOARD",
                              link_up=True, goal_enu=(0.5, 0.5, 1.0)),
        "track": TargetTrack(t=2.0, pos_enu=(4.0, -1.0, 0.0), vel_enu=(1.1, 0.0, 0.0)),
        "formation": Formation(t=3.0, sysids=[1, 2], goals_enu=[(0.0, 0.0, 1.0), (1.5, 0.0, 1.0)],
                               weights=[0.8, 0.2], status="solved", solve_ms=0.1, pmd_bound=0.02),
        "detection": Detection(t=4.0, elapsed_s=20.0, deadline_s=50.0, statistic=3.2, threshold=1.0,
                               pfa_bound=1e-3, pmd_bound=0.05, decision="radioactive", decided_at_s=20.0),
    }
    echoes: dict[str, bytes] = {}
    lock = threading.Lock()

    def on_echo(sample: zenoh.Sample) -> None:
        with lock:
            echoes[sample.attachment.to_bytes().decode()] = sample.payload.to_bytes()

    child = subprocess.Popen([sys.executable, "-c", ECHO_NODE, endpoint, keys.fleet],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with open_session(session_config("client", connect=(endpoint,))) as s:
            s.declare_subscriber(keys.prefix + "/echo", on_echo)
            alive = s.liveliness().declare_subscriber(keys.alive("*"), history=True)
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            alive_sample = alive.recv()
            assert str(alive_sample.key_expr) == keys.alive("echo")
            pubs = {name: s.declare_publisher(f"{keys.prefix}/request/{name}") for name in payloads}
            for pub in pubs.values():
                wait_for(lambda pub=pub: pub.matching_status.matching, 10, what="echo node subscribed")

            def all_echoed() -> bool:
                with lock:
                    if len(echoes) == len(payloads):
                        return True
                for name, p in payloads.items():
                    if name not in echoes:
                        pubs[name].put(encode(p))
                return False

            wait_for(all_echoed, 20, interval=0.1, what="every payload echoed")
            s.put(f"{keys.prefix}/request/quit", b"")
        assert child.wait(20) == 0, child.stderr.read() if child.stderr else ""
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    for name, payload in payloads.items():
        assert decode(echoes[name], type(payload)) == payload, name
    assert router_session.is_closed() is False
