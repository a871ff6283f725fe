"""Vehicle clocks: a vehicle's clock offset estimated from MAVLink and its count batches mapped by it.

From the pure parts up: ``gcs.core.timesync.ClockEstimator`` on synthetic round trips, its
``BatchMapper`` against a real ``GroundStation``'s overlap and future checks; the vehicle's
side in a real ``sitl-sim --clock-offset 5`` (SYSTEM_TIME, TIMESYNC, the count batches and
the target track on Zenoh); a real ``VehicleLink`` estimating that offset, which neither a
forged nor a replayed TIMESYNC answer moves; and ``ServeLoop`` holding, mapping and releasing
the batches of a scripted vehicle 5 s ahead. Every random number is seeded.
"""

from __future__ import annotations

import itertools
import logging
import math
import signal
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from conftest import free_port, wait_for
from sitl_helpers import MAV, SitlProcess, recv_until
from typer.testing import CliRunner

from gcs.config import DeploymentConfig, parse_config
from gcs.core.station import GroundStation
from gcs.core.timesync import WINDOW, BatchMapper, ClockEstimator
from gcs.service.bringup import Fleet
from gcs.service.links import LinkConfig, LinkReader, VehicleLink
from gcs.service.loop import Clock, Inbox, ServeLoop, Tick, ZenohPublisher
from protocol.mavlink import Setpoint, connect, system_time_msg, timesync_reply
from protocol.session import open_session, session_config
from protocol.topics import CountBatch, FleetKeys, TargetTrack, decode
from protocol.world import load_scenario
from sitl_sim import cli as sitl_cli
from sitl_sim.node import MAX_CLOCK_OFFSET_S, NodeConfig

AHEAD_S = 5.0

# The four clocks of gcs.core.timesync: station monotonic m = b + B, vehicle Unix = b + U,
# station Unix = m + W, so the vehicle is U - B - W ahead.
B_S = 2000.25
W_S = 1.7e9 - 2000.0
U_S = 1.7e9 + AHEAD_S + 0.25


def round_trip(est: ClockEstimator, m_sent: float, out_s: float, back_s: float, b_s: float = B_S) -> bool:
    """A request sent at station monotonic ``m_sent``, ``out_s`` s to the vehicle, ``back_s`` s back."""
    return est.add_round_trip(m_sent, m_sent + out_s - b_s, m_sent + out_s + back_s)


# --------------------------------------------------------------------------- the estimator


def test_no_offset_until_both_a_round_trip_and_a_system_time() -> None:
    est = ClockEstimator()
    assert est.offset_s(W_S) is None
    assert est.add_system_time(100.0 + U_S, 100.0)
    assert est.offset_s(W_S) is None and est.unix_minus_boot_s == pytest.approx(U_S)
    assert round_trip(est, 50.0, 0.002, 0.002)
    assert est.offset_s(W_S) == pytest.approx(AHEAD_S, abs=1e-6)

    other = ClockEstimator()
    assert round_trip(other, 50.0, 0.002, 0.002)
    assert other.offset_s(W_S) is None and other.boot_to_monotonic_s == pytest.approx(B_S)
    assert not other.add_system_time(0.0, 100.0), "time_unix_usec 0 means the vehicle has no Unix time"
    assert other.offset_s(W_S) is None


def test_the_offset_is_recovered_within_half_the_smallest_round_trip() -> None:
    rng = np.random.default_rng(11)
    est = ClockEstimator()
    m = 10.0
    for k in range(30):
        out, back = rng.uniform(0.001, 0.08, 2)
        assert round_trip(est, m, out, back)
        assert est.add_system_time(m + out - B_S + U_S, m + out - B_S)
        m += 1.0
        off = est.offset_s(W_S)
        assert off is not None and abs(off - AHEAD_S) <= 0.5 * est.round_trip_s + 1e-6, k
    # The station's wall clock set forward by 2 s: the vehicle is 2 s less ahead of it, at once.
    assert est.offset_s(W_S + 2.0) == pytest.approx(est.offset_s(W_S) - 2.0)


def test_the_smallest_round_trip_of_the_window_wins_and_ages_out() -> None:
    est = ClockEstimator()
    est.add_system_time(U_S, 0.0)
    # A quick but lopsided round trip (all of its 4 ms on the way back), then slow symmetric ones.
    assert round_trip(est, 0.0, 0.0, 0.004)
    quick = est.boot_to_monotonic_s
    assert quick == pytest.approx(B_S + 0.002) and est.round_trip_s == pytest.approx(0.004)
    for k in range(1, WINDOW):
        assert round_trip(est, float(k), 0.05, 0.05)
        assert est.boot_to_monotonic_s == quick, "a longer round trip replaced the shortest"
    # WINDOW round trips later the quick one has left the window: the best of the rest is used.
    assert round_trip(est, float(WINDOW), 0.03, 0.03)
    assert est.boot_to_monotonic_s == pytest.approx(B_S) and est.round_trip_s == pytest.approx(0.06)


def test_a_round_trip_over_a_second_is_rejected() -> None:
    est = ClockEstimator()
    est.add_system_time(U_S, 0.0)
    assert not round_trip(est, 0.0, 0.2, 0.9)
    assert not est.add_round_trip(1.0, 5.0, 0.9), "an answer before its request"
    assert not est.add_round_trip(math.nan, 5.0, 1.0)
    assert est.offset_s(W_S) is None
    assert round_trip(est, 2.0, 0.3, 0.3)
    assert not round_trip(est, 3.0, 1.0, 0.5)
    assert est.round_trip_s == pytest.approx(0.6)


def test_a_jump_of_the_vehicles_clocks_forgets_what_came_before() -> None:
    est = ClockEstimator()
    for k in range(3):
        round_trip(est, float(k), 0.01, 0.01)
        est.add_system_time(k + U_S, float(k))
    assert est.offset_s(W_S) == pytest.approx(AHEAD_S)
    # The vehicle reboots: its time since boot starts again, 100 s later on the station's clock.
    assert round_trip(est, 100.0, 0.01, 0.01, b_s=B_S + 100.0)
    assert est.jumps == 1
    assert est.offset_s(W_S) is None, "a new round trip with the old Unix clock of the old boot"
    est.add_system_time(1.0 + U_S + 100.0, 1.0)
    assert est.offset_s(W_S) == pytest.approx(AHEAD_S)
    # Its Unix clock set 3 s back: the round trips are forgotten too, until the next one.
    est.add_system_time(2.0 + U_S + 97.0, 2.0)
    assert est.jumps == 2 and est.offset_s(W_S) is None
    round_trip(est, 102.0, 0.01, 0.01, b_s=B_S + 100.0)
    assert est.offset_s(W_S) == pytest.approx(AHEAD_S - 3.0)


# --------------------------------------------------------------------------- the mapping


def deployment(port: int = 14540) -> DeploymentConfig:
    return parse_config(f'on_decision = "hold"\n\n[[vehicles]]\nsysid = 1\n'
                        f'endpoint = "udpin:127.0.0.1:{port}"\n', where="<timesync>")


@pytest.fixture(scope="module")
def station_config() -> DeploymentConfig:
    return deployment()


def station_at(cfg: DeploymentConfig, t: float) -> GroundStation:
    """A fresh station whose time is ``t`` (s, its Unix clock)."""
    gs = GroundStation(cfg.station)
    gs.data_link(True, t)
    return gs


NOW = 1.7e9
"""The station's time in the mapping tests (s)."""


def vehicle_batches(n: int, start: float, seq0: int = 0, length: float = 0.1) -> list[CountBatch]:
    """``n`` adjacent batches of sysid 1 from ``start`` (s, the vehicle's clock), as a detector makes them."""
    out, t = [], start
    for k in range(n):
        out.append(CountBatch(sysid=1, seq=seq0 + k, t0=t, t1=t + length, counts=k % 3))
        t = out[-1].t1
    return out


def test_adjacent_batches_stay_adjacent_as_the_estimate_moves(station_config: DeploymentConfig) -> None:
    rng = np.random.default_rng(5)
    batches = vehicle_batches(100, NOW + AHEAD_S - 12.0)
    # The estimate wanders by a millisecond or so from batch to batch, as a real one does.
    estimates = AHEAD_S + np.cumsum(rng.uniform(-1e-3, 1e-3, len(batches)))
    gs, mapper = station_at(station_config, NOW), BatchMapper()
    mapped = [mapper.map([b], {1: float(e)})[0] for b, e in zip(batches, estimates, strict=True)]
    assert [gs.add_counts(m) for m in mapped] == ["accepted"] * len(mapped)
    for a, b in itertools.pairwise(mapped):
        assert b.t0 == a.t1, "a gap or an overlap between adjacent batches"
    for m, b, e in zip(mapped, batches, estimates, strict=True):
        assert m.t1 == pytest.approx(b.t1 - e, abs=0.01) and m.seq == b.seq and m.counts == b.counts
        assert m.t1 - m.t0 == pytest.approx(0.1, rel=0.1)

    # Mapped batch by batch with each estimate as it stands, the same stream breaks the station's rule.
    naive = station_at(station_config, NOW)
    refusals = [naive.add_counts(CountBatch(sysid=1, seq=b.seq, t0=b.t0 - e, t1=b.t1 - e))
                for b, e in zip(batches, estimates, strict=True)]
    assert "overlap" in refusals


def test_a_gap_stays_a_gap_and_a_step_is_taken_at_once(station_config: DeploymentConfig) -> None:
    gs, mapper = station_at(station_config, NOW), BatchMapper()
    first = vehicle_batches(5, NOW + AHEAD_S - 10.0)
    later = vehicle_batches(5, first[-1].t1 + 0.3, seq0=8)   # three batches lost on the way
    out = mapper.map(first, {1: AHEAD_S}) + mapper.map(later[:1], {1: AHEAD_S + 0.002})
    assert out[5].t0 - out[4].t1 == pytest.approx(0.3, abs=1e-6)   # to a float of 1.7e9 s
    # The vehicle's clocks were set 1 s back under its batches: the estimate is taken at once.
    out += mapper.map(later[1:], {1: AHEAD_S - 1.0})
    assert out[6].t1 == pytest.approx(later[1].t1 - (AHEAD_S - 1.0))
    assert [gs.add_counts(m) for m in out] == ["accepted"] * len(out)


def test_batches_wait_for_the_offset_and_come_out_in_order(station_config: DeploymentConfig) -> None:
    gs, mapper = station_at(station_config, NOW), BatchMapper()
    batches = vehicle_batches(8, NOW + AHEAD_S - 3.0)
    stranger = CountBatch(sysid=9, seq=0, t0=NOW - 1.0, t1=NOW - 0.9)
    assert mapper.map([*batches[:5], stranger], {1: None}) == [stranger], "a stranger's batch is not held"
    assert gs.add_counts(stranger) == "unknown_sysid"
    assert mapper.held(1) == 5
    assert mapper.map([], {1: None}) == []
    # The offset is known: the held batches first, oldest first, then the new ones.
    out = mapper.map(batches[5:], {1: AHEAD_S})
    assert [b.seq for b in out] == list(range(8)) and mapper.held(1) == 0
    assert [gs.add_counts(m) for m in out] == ["accepted"] * 8
    assert all(b.t0 == a.t1 for a, b in itertools.pairwise(out))
    # A copy of an accepted batch is mapped as the others were and refused; the genuine next one is not.
    copy, nxt = batches[6], vehicle_batches(1, batches[-1].t1, seq0=8)[0]
    replayed, genuine = mapper.map([copy, nxt], {1: AHEAD_S})
    assert gs.add_counts(replayed) == "overlap"
    assert genuine.t0 == out[-1].t1 and gs.add_counts(genuine) == "accepted"


def test_a_full_hold_drops_the_oldest_and_counts_them(caplog: pytest.LogCaptureFixture) -> None:
    mapper = BatchMapper(hold_max=3)
    batches = vehicle_batches(14, NOW)
    with caplog.at_level(logging.WARNING, logger="gcs.core.timesync"):
        assert mapper.map(batches, {1: None}) == []
    assert mapper.dropped == {1: 11} and mapper.held(1) == 3
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 2 and "oldest dropped (1 so far)" in warned[0] and "(10 so far)" in warned[1]
    assert [b.seq for b in mapper.map([], {1: 0.0})] == [11, 12, 13]


# --------------------------------------------------------------------------- the vehicle's side


def test_clock_offset_out_of_range_is_refused_with_exit_code_2() -> None:
    runner = CliRunner()
    for value in ("nan", "1e9", "-inf"):
        r = runner.invoke(sitl_cli.app, ["--clock-offset", value, "--zenoh", "none"])
        assert r.exit_code == 2, (value, r.output)
        assert "--clock-offset" in r.output
    with pytest.raises(ValueError, match="clock_offset_s"):
        NodeConfig(n_vehicles=1, scenario=load_scenario("paper"), clock_offset_s=math.inf)
    assert sitl_cli._MAX_CLOCK_OFFSET_S == MAX_CLOCK_OFFSET_S, "the command line and the node disagree"


@pytest.fixture
def router() -> Iterator[tuple[str, Any]]:
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with open_session(session_config("router", listen=[ep], connect=[])) as s:
        yield ep, s


def pack(msg: Any) -> bytes:
    """``msg`` as vehicle 1's autopilot sends it."""
    return bytes(msg.pack(MAV.MAVLink(None, srcSystem=1, srcComponent=1)))


@pytest.mark.timeout(60)
def test_sitl_sim_vehicles_keep_their_own_clock_and_a_link_estimates_it(router: tuple[str, Any]) -> None:
    """One ``sitl-sim --clock-offset 5``: pymavlink on its GCS link, Zenoh, a ``VehicleLink`` on its
    offboard link; then the vehicle dies and a forger answers from its address."""
    ep, session = router
    keys = FleetKeys("clockahead")
    counts: list[CountBatch] = []
    tracks: list[tuple[float, TargetTrack]] = []

    def on_counts(sample: Any) -> None:
        d = decode(sample.payload.to_bytes(), CountBatch)
        if isinstance(d, CountBatch):
            counts.append(d)

    def on_track(sample: Any) -> None:
        d = decode(sample.payload.to_bytes(), TargetTrack)
        if isinstance(d, TargetTrack):
            tracks.append((time.time(), d))

    subs = [session.declare_subscriber(keys.counts(), on_counts),
            session.declare_subscriber(keys.target_track, on_track)]
    sitl = SitlProcess(1, zenoh=[ep], args=["--clock-offset", str(AHEAD_S), "--fleet", "clockahead"],
                       listen_offboard=False)
    base = sitl.port(0)
    try:
        with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}")) as link, sitl:
            # The vehicle's side, on its GCS link: SYSTEM_TIME 5 s ahead, TIMESYNC answered as PX4.
            conn = sitl.gcs
            st = recv_until(conn, "SYSTEM_TIME", timeout=15)
            assert st is not None, "no SYSTEM_TIME"
            # Within the simulator's lag behind real time (a step, more on a loaded machine).
            assert st.time_unix_usec / 1e6 - time.time() == pytest.approx(AHEAD_S, abs=0.25)
            ts1 = int(np.random.default_rng(3).integers(1, 2**62))
            conn.mav.timesync_send(0, ts1)
            answer = recv_until(conn, "TIMESYNC", lambda m: m.ts1 == ts1, timeout=5)
            assert answer is not None, "no TIMESYNC answer with our ts1"
            st = recv_until(conn, "SYSTEM_TIME", timeout=5)
            assert answer.tc1 / 1e9 == pytest.approx(st.time_boot_ms / 1e3, abs=1.1), "tc1 is not boot time"
            wait_for(lambda: len(counts) >= 5 and len(tracks) >= 5, 15, what="counts and tracks on Zenoh")
            now = time.time()
            assert all(b.t1 - now == pytest.approx(AHEAD_S, abs=1.0) for b in counts[-5:])
            assert all(t.t - received == pytest.approx(0.0, abs=0.5) for received, t in tracks[-5:]), \
                "the target track left the host's clock"

            # The station's side, on the offboard link.
            assert link.wait_until(lambda s: s.clock_offset_s is not None, 15)
            # The round trip in use is the quickest of the last 8: one the simulator answered on time.
            wait_for(lambda: abs(link.snapshot().clock_offset_s - AHEAD_S) < 0.02, 10, what="the offset")
            # The vehicle goes; a forger answers from its very address a request never sent.
            host, port = link.peer
            assert sitl.proc is not None
            sitl.proc.send_signal(signal.SIGKILL)
            sitl.proc.wait(5)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as forger:
                forger.bind((host, port))
                # Once this is read, so is everything the vehicle sent before it died.
                forger.sendto(pack(MAV.MAVLink_statustext_message(MAV.MAV_SEVERITY_INFO, b"forger", 0, 0)),
                              (host, base))
                assert link.wait_until(lambda s: "forger" in s.statustext, 5)
                estimate, stale = link.snapshot().clock_offset_s, link.stats().stale_timesync
                forger.sendto(pack(MAV.MAVLink_timesync_message(123_000_000_000, 987_654_321)), (host, base))
                wait_for(lambda: link.stats().stale_timesync == stale + 1, 5, what="the forged answer read")
            assert link.snapshot().clock_offset_s == estimate
    finally:
        for s in subs:
            s.undeclare()


def heartbeat(vehicle: Any) -> None:
    """A HEARTBEAT of a disarmed quadrotor's autopilot from the scripted ``vehicle``."""
    vehicle.mav.heartbeat_send(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, 0, 0, MAV.MAV_STATE_STANDBY)


class ManualClock:
    """A monotonic clock that moves only when the test says so, s."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.mark.timeout(30)
def test_a_replayed_answer_moves_nothing() -> None:
    port = free_port()
    clock = ManualClock(50.0)
    link = VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{port}"), clock=clock, wall=lambda: EPOCH_S + clock())
    reader = LinkReader([link])
    vehicle = connect(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    booted_at = 10.0   # on the station's monotonic clock; the vehicle's Unix clock is AHEAD_S ahead

    def until(cond: Callable[[], Any], what: str) -> Any:
        def step() -> Any:
            clock.t += 0.01
            reader.poll()
            return cond()
        return wait_for(step, 5, what=what)

    def system_time() -> None:
        boot_ms = round((clock.t - booted_at) * 1e3)
        vehicle.mav.send(system_time_msg(boot_ms, round((EPOCH_S + booted_at + AHEAD_S) * 1e6)))

    try:
        heartbeat(vehicle)
        system_time()
        until(lambda: link.snapshot().link_up and link.stats().messages == 2, "the link up, the time told")
        link.check_loss()   # what the reader does every 0.1 s: the first request is due at once
        request = vehicle.recv_match(type="TIMESYNC", blocking=True, timeout=5)
        assert request is not None and request.tc1 == 0 and request.ts1 == round(clock.t * 1e9)
        boot_s = clock.t - booted_at
        answer = timesync_reply(request, round(boot_s * 1e9))
        vehicle.mav.send(answer)
        until(lambda: link.snapshot().clock_offset_s is not None, "an offset")
        estimate = link.snapshot().clock_offset_s
        assert estimate == pytest.approx(AHEAD_S, abs=0.02)
        # The same answer again, and another for the same request: it was answered already.
        vehicle.mav.send(answer)
        vehicle.mav.send(timesync_reply(request, round((boot_s - 3.0) * 1e9)))
        until(lambda: link.stats().stale_timesync == 2, "both replays read")
        assert link.snapshot().clock_offset_s == estimate
    finally:
        link.close()
        vehicle.close()


# --------------------------------------------------------------------------- the loop


EPOCH_S = 1.7e9


class LoopRig:
    """A ``ServeLoop`` on a manual clock, over a real link to a scripted vehicle whose clock is ahead."""

    def __init__(self, session: Any, clock_sync: str) -> None:
        port = free_port()
        self.cfg = deployment(port)
        self.clock = ManualClock(100.0)
        self.wall = lambda: EPOCH_S + self.clock()
        link_cfg = LinkConfig(1, f"udpin:127.0.0.1:{port}", link_loss_s=30.0,
                              clock_sync=clock_sync == "mavlink")
        self.link = VehicleLink(link_cfg, clock=self.clock, wall=self.wall)
        self.vehicle = connect(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.inbox = Inbox()
        self.loop = ServeLoop(Fleet([self.link], self.cfg.rates.setpoint_hz), GroundStation(self.cfg.station),
                              ZenohPublisher(session, self.cfg.keys, self.cfg.sysids), self.inbox,
                              rates=self.cfg.rates, on_decision="hold", reader=LinkReader([self.link]),
                              clock=Clock(monotonic=self.clock, wall=self.wall), clock_sync=clock_sync)

    def vehicle_now(self) -> float:
        """The vehicle's Unix clock now, s."""
        return self.wall() + AHEAD_S

    def boot_s(self) -> float:
        """The vehicle's time since boot now, s: it booted 30 s before the station's clock read 70 s."""
        return self.clock() - 70.0

    def system_time(self) -> None:
        """The vehicle tells its Unix time (AHEAD_S ahead of the station's)."""
        self.vehicle.mav.send(system_time_msg(round(self.boot_s() * 1e3),
                                              round((self.vehicle_now() - self.boot_s()) * 1e6)))

    def up(self) -> None:
        """The vehicle's heartbeat and time, until the link has both."""
        heartbeat(self.vehicle)
        self.system_time()
        self.tick_until(lambda _: self.link.snapshot().link_up and self.link.stats().messages == 2,
                        "the vehicle's heartbeat and SYSTEM_TIME")

    def tick(self) -> Tick:
        self.clock.t += 0.01
        return self.loop.tick()

    def tick_until(self, cond: Callable[[Tick], Any], what: str) -> Tick:
        for _ in range(1000):
            tick = self.tick()
            if cond(tick):
                return tick
        pytest.fail(f"no tick in 1000 saw {what}")

    def counts(self, *batches: CountBatch) -> None:
        for b in batches:
            self.inbox.on_counts(self.cfg.keys.counts(b.sysid), b)

    def close(self) -> None:
        self.link.close()
        self.vehicle.close()


@pytest.fixture(scope="module")
def loop_session() -> Iterator[Any]:
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with open_session(session_config("router", connect=(), listen=(ep,))) as session:
        yield session


@pytest.mark.timeout(60)
def test_the_loop_holds_maps_and_releases_a_vehicles_batches(loop_session: Any,
                                                             caplog: pytest.LogCaptureFixture) -> None:
    rig = LoopRig(loop_session, "mavlink")
    try:
        rig.up()
        batches = vehicle_batches(4, rig.vehicle_now() - 0.4)
        rig.counts(*batches[:3], CountBatch(sysid=7, seq=0, t0=EPOCH_S, t1=EPOCH_S + 0.1))
        tick = rig.tick_until(lambda t: t.step.detection.refused, "the stranger's batch refused")
        assert tick.step.detection.refused == {"unknown_sysid": 1}, "the vehicle's batches went in unmapped"

        # The vehicle answers the link's TIMESYNC request: the offset is known.
        rig.link.check_loss()   # what the reader does every 0.1 s: the first request is due at once
        request = rig.vehicle.recv_match(type="TIMESYNC", blocking=True, timeout=5)
        assert request is not None and request.tc1 == 0
        rig.vehicle.mav.send(timesync_reply(request, round(rig.boot_s() * 1e9)))
        with caplog.at_level(logging.INFO, logger="gcs.service.loop"):
            rig.tick_until(lambda _: rig.link.snapshot().clock_offset_s is not None, "the clock offset")
            rig.tick()
        assert rig.link.snapshot().clock_offset_s == pytest.approx(AHEAD_S, abs=0.02)
        assert any("sysid 1: clock offset +5.0" in r.getMessage() and "ahead of the station" in r.getMessage()
                   for r in caplog.records)
        # Released and accepted: a copy of one of them is now an overlap; the next batch is not.
        rig.counts(batches[1], batches[3])
        tick = rig.tick_until(lambda t: "overlap" in t.step.detection.refused, "the copy refused")
        for _ in range(5):
            tick = rig.tick()
        assert tick.step.detection.refused == {"unknown_sysid": 1, "overlap": 1}
    finally:
        rig.close()


@pytest.mark.timeout(60)
def test_without_clock_sync_the_stamps_are_taken_as_they_are(loop_session: Any) -> None:
    rig = LoopRig(loop_session, "none")
    try:
        rig.up()
        rig.counts(*vehicle_batches(2, rig.vehicle_now() - 0.2))
        tick = rig.tick_until(lambda t: t.step.detection.refused, "a refusal")
        assert tick.step.detection.refused == {"future": 1}
        tick = rig.tick_until(lambda t: t.step.detection.refused.get("future") == 2, "both refused")
        # No TIMESYNC, though the vehicle told its time: none ahead of a setpoint sent after the check.
        rig.link.check_loss()
        rig.link.send_setpoint(Setpoint(pos_enu=(0.0, 0.0, 1.0)))
        msg = rig.vehicle.recv_match(type=["TIMESYNC", "SET_POSITION_TARGET_LOCAL_NED"], blocking=True,
                                     timeout=5)
        assert msg is not None and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    finally:
        rig.close()


@pytest.mark.timeout(60)
def test_a_vehicle_heard_without_an_offset_is_warned_of_and_its_batches_held(
        loop_session: Any, caplog: pytest.LogCaptureFixture) -> None:
    rig = LoopRig(loop_session, "mavlink")
    try:
        heartbeat(rig.vehicle)
        rig.tick_until(lambda _: rig.link.snapshot().link_up, "the vehicle's heartbeat")
        rig.counts(*vehicle_batches(3, rig.vehicle_now() - 0.3))
        with caplog.at_level(logging.WARNING, logger="gcs.service.loop"):
            for _ in range(3):   # a batch of a key per tick
                rig.tick()
            rig.clock.t += 4.9
            rig.tick()
            assert not caplog.records, "warned before 5 s"
            rig.clock.t += 0.1
            tick = rig.tick()
        (warning,) = [r.getMessage() for r in caplog.records]
        assert "sysid 1: heard for 5 s and no clock offset yet" in warning and "held (3 now)" in warning
        assert tick.step.detection.refused == {}, "held batches went to the station"
    finally:
        rig.close()
