"""``gcs.service.loop.ServeLoop``'s tick, phase by phase, over real parts and no process of its own.

The vehicle is this test: a pymavlink connection on loopback UDP that says what the
test wants said, at the other end of a real ``VehicleLink``. The loop has a real
``GroundStation``, a real bring-up sequencer, a real Zenoh session for its outputs and
a clock the test moves by hand. The test calls ``tick`` itself, and the link's
``LinkReader`` never starts its thread, so the link is read inside a tick or not at all.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
import zenoh
from conftest import free_port, wait_for

from gcs.config import DeploymentConfig, parse_config
from gcs.core.station import GroundStation
from gcs.service.bringup import Fleet
from gcs.service.links import LinkConfig, LinkReader, VehicleLink
from gcs.service.loop import Clock, Inbox, ServeLoop, Tick, ZenohPublisher
from protocol.mavlink import Px4MainMode, connect, mavlink, px4_custom_mode
from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, decode

EPOCH_S = 1.7e9
"""The wall clock's reading at the manual clock's 0 (the station runs on the wall clock)."""
PERIOD_S = 0.01  # the loop's period at the default 100 Hz
LINK_LOSS_S = 30.0
"""Longer than any wait of ``Rig.tick_until`` on the manual clock, so that only the test loses the link."""


class ManualClock:
    """A monotonic clock that moves only when the test says so, s."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@dataclass
class Rig:
    """The loop under test and the parts the test drives or looks at."""

    loop: ServeLoop
    link: VehicleLink
    fleet: Fleet
    vehicle: Any
    """The vehicle's end of the link (pymavlink), system 1, component 1."""
    clock: ManualClock
    link_t0: float
    detections: list[Detection]

    def tick(self) -> Tick:
        """One tick, a period after the last one."""
        self.clock.t += PERIOD_S
        return self.loop.tick()

    def tick_until(self, cond: Callable[[Tick], bool], what: str) -> Tick:
        """Tick until ``cond`` holds after a tick (a datagram on loopback takes a tick or two)."""
        ticks = int(0.5 * LINK_LOSS_S / PERIOD_S)
        for _ in range(ticks):
            tick = self.tick()
            if cond(tick):
                return tick
        pytest.fail(f"no tick in {ticks} saw {what}")

    def heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        self.vehicle.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                        px4_custom_mode(Px4MainMode.OFFBOARD), mavlink.MAV_STATE_ACTIVE)

    def setpoint(self) -> Any:
        """The next SET_POSITION_TARGET_LOCAL_NED the vehicle receives (fails after 5 s)."""
        msg = self.vehicle.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=5.0)
        assert msg is not None, "no setpoint reached the vehicle"
        return msg


def _config(port: int) -> DeploymentConfig:
    return parse_config(f'on_decision = "hold"\n\n[[vehicles]]\nsysid = 1\n'
                        f'endpoint = "udpin:127.0.0.1:{port}"\n', where="<serve loop>")


@pytest.fixture
def rig() -> Iterator[Rig]:
    port = free_port()
    cfg = _config(port)
    clock = ManualClock(100.0)
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    detections: list[Detection] = []

    def on_detection(sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), Detection)
        if not isinstance(d, DecodeError):
            detections.append(d)

    stop = threading.Event()
    link = VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{port}", link_loss_s=LINK_LOSS_S), clock=clock)
    link_t0 = clock.t
    vehicle = connect(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    fleet = Fleet([link], cfg.rates.setpoint_hz)
    try:
        with open_session(session_config("router", connect=(), listen=(zenoh_ep,))) as session:
            session.declare_subscriber(cfg.keys.detection, on_detection)
            loop = ServeLoop(fleet, GroundStation(cfg.station), ZenohPublisher(session, cfg.keys, cfg.sysids),
                             Inbox(), rates=cfg.rates, on_decision=cfg.on_decision, reader=LinkReader([link]),
                             clock=Clock(monotonic=clock, wall=lambda: EPOCH_S + clock()))
            fleet.start(stop)
            yield Rig(loop, link, fleet, vehicle, clock, link_t0, detections)
    finally:
        stop.set()
        fleet.join(5.0)
        link.close()
        vehicle.close()


@pytest.mark.timeout(60)
def test_a_tick_sends_what_the_last_one_computed_then_steps_on_what_it_read(rig: Rig) -> None:
    link = rig.link
    first = rig.tick()
    # The first tick publishes the detection of its own step (for the next tick's instant).
    wait_for(lambda: any(d.t == pytest.approx(EPOCH_S + first.t_s + PERIOD_S) for d in rig.detections[:]),
             10, what="the first tick's detection on Zenoh")
    rig.heartbeat()
    rig.tick_until(lambda _: link.snapshot().link_up, "the vehicle's heartbeat")
    # Armed and in OFFBOARD already: the bring-up sequencer puts it in the team.
    wait_for(lambda: rig.fleet.active({1: link.snapshot()}) == [1], 10, what="vehicle 1 in the team")
    tick = rig.tick()
    assert tick.active == (1,)
    assert tick.step.team == () and tick.step.setpoints == {}, "a station step without any position"

    # 1 m north, 2 m east, 3 m up: ENU (2, 1, 3).
    rig.vehicle.mav.local_position_ned_send(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)

    def read(_: Tick) -> bool:
        assert link.setpoints_sent == 0
        return link.snapshot().pos_enu is not None

    k = rig.tick_until(read, "the vehicle's position")
    # Read in tick k (only ticks read the link), in the station in tick k: the team, and its
    # hold where the vehicle is.
    assert k.step.team == (1,)
    assert tuple(k.step.setpoints[1].pos_enu) == pytest.approx((2.0, 1.0, 3.0))
    assert link.setpoints_sent == 0, "tick k sent its own setpoint"

    k1 = rig.tick()
    assert link.setpoints_sent == 1
    sp = rig.setpoint()
    assert (sp.x, sp.y, sp.z) == pytest.approx((1.0, 2.0, -3.0))
    assert sp.time_boot_ms == pytest.approx(1e3 * (k1.t_s - rig.link_t0), abs=1), "not sent at tick k + 1"

    # The heartbeat goes silent for longer than the link-loss timeout. The next tick still sends
    # tick k + 1's setpoint first; its read then finds the link lost and its step drops the vehicle.
    rig.clock.t += LINK_LOSS_S
    k2 = rig.tick()
    assert link.setpoints_sent == 2
    assert rig.setpoint().time_boot_ms == pytest.approx(1e3 * (k2.t_s - rig.link_t0), abs=1)
    assert not link.snapshot().link_up
    assert k2.active == () and k2.step.setpoints == {}
