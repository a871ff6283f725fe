"""``gcs.service.loop.Inbox``: bounded count-batch queues per key, and the router's state.

Everything goes through real Zenoh sessions on loopback, as in ``gcs serve``: a router,
a publisher session for the detectors (genuine and forged) and the station's session,
whose subscriber and transport-events listener feed the inbox on Zenoh's threads. The
test takes from the inbox as the tick does; while it takes nothing, the tick is stalled.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from conftest import free_port, wait_for

from gcs.service.loop import COUNTS_QUEUE_PER_KEY, Inbox
from protocol.session import open_session, safe_handler, session_config
from protocol.topics import CountBatch, FleetKeys, encode

KEYS = FleetKeys("inbox")
PERIOD_S = 0.01  # a tick at the default 100 Hz


def _batch(rng: np.random.Generator, sysid: int, seq: int) -> CountBatch:
    """Batch ``seq`` of vehicle ``sysid``'s detector at 10 Hz."""
    return CountBatch(sysid=sysid, seq=seq, t0=1.7e9 + 0.1 * seq, t1=1.7e9 + 0.1 * (seq + 1),
                      counts=int(rng.poisson(3.0)))


@contextlib.contextmanager
def _station(endpoint: str) -> Iterator[Inbox]:
    """A router at ``endpoint``, and the station's client session feeding a fresh inbox through it."""
    inbox = Inbox()
    with open_session(session_config("router", connect=(), listen=(endpoint,))), \
            open_session(session_config("client", connect=(endpoint,))) as session:
        session.declare_subscriber(KEYS.counts("*"), safe_handler(CountBatch, inbox.on_counts))
        yield inbox


def _publish(session: zenoh.Session, batches: list[CountBatch]) -> None:
    # BLOCK: no sample is lost in Zenoh, so every drop counted is the inbox's.
    pubs: dict[int, zenoh.Publisher] = {}
    for b in batches:
        if b.sysid not in pubs:
            pubs[b.sysid] = session.declare_publisher(KEYS.counts(b.sysid),
                                                      congestion_control=zenoh.CongestionControl.BLOCK)
        pubs[b.sysid].put(encode(b))


def _take_all(inbox: Inbox, n: int, timeout_s: float) -> list[list[CountBatch]]:
    """Take as the ticks do, every period, until ``n`` batches came; what each take got."""
    takes: list[list[CountBatch]] = []
    deadline = time.monotonic() + timeout_s
    while sum(map(len, takes)) < n:
        assert time.monotonic() < deadline, f"{sum(map(len, takes))} of {n} batches taken in {timeout_s} s"
        takes.append(inbox.take(per_key=1)[1])
        time.sleep(PERIOD_S)  # the tick's period: pacing, not waiting for anything
    return takes


@pytest.mark.timeout(60)
def test_a_flood_on_one_key_neither_drops_nor_holds_up_another_keys_batches(
        caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(7)
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    n_forged, n_genuine = 20 * COUNTS_QUEUE_PER_KEY, 10
    forged = [_batch(rng, 1, k) for k in range(n_forged)]
    genuine = [_batch(rng, 2, k) for k in range(n_genuine)]
    # Vehicle 2's batches come in the middle of the flood of forged ones on vehicle 1's key.
    mixed = forged[:n_forged // 2] + genuine + forged[n_forged // 2:]
    caplog.set_level(logging.WARNING, logger="gcs.service.loop")
    with _station(endpoint) as inbox:
        t0 = time.monotonic()
        with open_session(session_config("client", connect=(endpoint,))) as sender:
            _publish(sender, mixed)
            excess = n_forged - COUNTS_QUEUE_PER_KEY
            # Nothing is taken meanwhile: the whole flood meets a stalled tick.
            wait_for(lambda: inbox.dropped.get(KEYS.counts(1), 0) >= excess, 20, what="the flood dropped")
        elapsed = time.monotonic() - t0
        assert inbox.dropped == {KEYS.counts(1): excess}

        takes = _take_all(inbox, COUNTS_QUEUE_PER_KEY + n_genuine, 20)
    got = [b for take in takes for b in take]
    assert [b.seq for b in got if b.sysid == 2] == list(range(n_genuine)), "a genuine batch lost"
    # The queue of the flooded key kept its oldest; the newest beyond the bound were dropped.
    assert [b.seq for b in got if b.sysid == 1] == list(range(COUNTS_QUEUE_PER_KEY))
    # One batch per key per take: vehicle 2's are all out within its own ten takes, not after
    # the flood's backlog.
    assert max(k for k, take in enumerate(takes) if any(b.sysid == 2 for b in take)) == n_genuine - 1
    warnings = [r for r in caplog.records if "floods count batches" in r.getMessage()]
    assert 1 <= len(warnings) <= 1 + elapsed / 5.0, [r.getMessage() for r in warnings]
    assert KEYS.counts(1) in warnings[0].getMessage()


@pytest.mark.timeout(60)
def test_genuine_traffic_of_a_hundred_vehicles_over_a_stalled_second_drops_nothing() -> None:
    rng = np.random.default_rng(11)
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    sysids = range(1, 101)
    # A second of 10 Hz batches from every vehicle, all arriving while the tick is stalled.
    second = [_batch(rng, s, k) for k in range(10) for s in sysids]
    with _station(endpoint) as inbox:
        with open_session(session_config("client", connect=(endpoint,))) as sender:
            _publish(sender, second)
            takes = _take_all(inbox, len(second), 20)
        assert inbox.dropped == {}
    got = [b for take in takes for b in take]
    for s in sysids:
        assert [b.seq for b in got if b.sysid == s] == list(range(10)), s
    # Each take hands out at most one of a vehicle's: the backlog drains at ten times the rate
    # the batches come at.
    assert all(len({b.sysid for b in take}) == len(take) for take in takes)


@pytest.mark.timeout(60)
def test_the_router_lost_and_back_is_loud_and_in_the_state_the_tick_takes(
        caplog: pytest.LogCaptureFixture) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    caplog.set_level(logging.INFO, logger="gcs.service.loop")

    def messages(text: str) -> list[str]:
        return [r.getMessage() for r in caplog.records if text in r.getMessage()]

    inbox = Inbox()
    # A peer opens without a router (a client would wait for one inside ``zenoh.open``).
    with open_session(session_config("peer", connect=(endpoint,))) as session:
        session.info.declare_transport_events_listener(inbox.on_transport, history=True)
        assert inbox.take(per_key=1)[2] is None, "no router yet, and the grace is not over"
        inbox.router_grace_over(2.0, endpoint)
        assert inbox.take(per_key=1)[2] is False
        assert len(messages(f"no Zenoh router at {endpoint} after 2 s")) == 1

        # The state is set before the line is logged: wait for the line.
        with open_session(session_config("router", connect=(), listen=(endpoint,))):
            wait_for(lambda: messages("Zenoh router back after"), 20, what="the router connected")
            assert inbox.take(per_key=1)[2] is True
            assert not messages("Zenoh router lost")
        wait_for(lambda: messages("Zenoh router lost"), 5, what="the router's loss noticed")
        assert inbox.take(per_key=1)[2] is False
        (lost,) = [r for r in caplog.records if "Zenoh router lost" in r.getMessage()]
        assert lost.levelno == logging.WARNING
        assert "no count batches or target track until it is back" in lost.getMessage()

        with open_session(session_config("router", connect=(), listen=(endpoint,))):
            wait_for(lambda: len(messages("Zenoh router back after")) == 2, 20, what="the router back")
            assert inbox.take(per_key=1)[2] is True
        # A late grace changes nothing once a router was seen.
        inbox.router_grace_over(2.0, endpoint)
        assert len(messages("no Zenoh router at")) == 1


def test_a_closed_inbox_takes_nothing_and_drops_nothing() -> None:
    """After the mission the landing takes seconds: batches then are ignored, not a flood."""
    inbox = Inbox(queue_per_key=4)
    inbox.close()
    for k in range(10):
        batch = CountBatch(sysid=1, seq=k, t0=k * 0.1, t1=k * 0.1 + 0.1, counts=0)
        inbox.on_counts("radswarm/f/vehicle/1/counts", batch)
    assert inbox.dropped == {}
    assert inbox.take(10)[1] == []
