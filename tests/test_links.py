"""gcs/links.py against a real ``sitl-sim`` process over UDP loopback."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port, stop_process, wait_for

from gcs.links import LinkConfig, VehicleLink
from protocol.mavlink import Setpoint, SigningKey, mavlink

SITL = str(Path(sys.executable).with_name("sitl-sim"))


def start_sitl(base: int, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([SITL, "--vehicles", "1", "--base-port", str(base), "--gcs-port",
                             str(free_port()), "--zenoh", "none", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture
def vehicle() -> Iterator[tuple[int, subprocess.Popen[bytes]]]:
    base = free_port()
    proc = start_sitl(base)
    try:
        yield base, proc
    finally:
        stop_process(proc)


@pytest.mark.timeout(90)
def test_bring_up_fly_land_and_record(vehicle, tmp_path: Path) -> None:
    base, _ = vehicle
    tlog = tmp_path / "vehicle-1.tlog"
    with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}", tlog_path=tlog)) as link:
        assert link.wait_until(lambda s: s.link_up and s.pos_enu is not None, 10)
        start = link.snapshot()
        assert start.mode == "AUTO.LOITER" and not start.armed
        assert start.pos_enu[2] == pytest.approx(0, abs=0.05)
        assert link.arm().ok
        assert link.takeoff().ok
        assert link.wait_until(lambda s: s.mode == "AUTO.TAKEOFF", 5)
        assert link.wait_until(lambda s: s.mode == "AUTO.LOITER" and s.landed_state == "in_air", 30)
        goal = (start.pos_enu[0] + 1.0, start.pos_enu[1] - 1.0, 2.0)
        for _ in range(20):
            link.send_setpoint(Setpoint(pos_enu=goal, yaw_enu=0.5))
        assert link.offboard().ok

        def at_goal(s) -> bool:
            link.send_setpoint(Setpoint(pos_enu=goal, yaw_enu=0.5))
            return s.mode == "OFFBOARD" and math.dist(s.pos_enu, goal) < 0.1 and abs(s.yaw_enu - 0.5) < 0.05

        wait_for(lambda: at_goal(link.snapshot()), 20, interval=0.02, what="vehicle at the ENU goal")
        assert link.land().ok
        assert link.wait_until(lambda s: not s.armed and s.landed_state == "on_ground", 40)
        assert any("auto-disarm" in t for t in link.snapshot().statustext)
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_ACK", "EXTENDED_SYS_STATE"} <= kinds


@pytest.mark.timeout(60)
def test_link_loss_and_return(tmp_path: Path) -> None:
    base = free_port()
    proc = start_sitl(base)
    try:
        with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}", link_loss_s=1.5)) as link:
            assert link.wait_until(lambda s: s.link_up, 10)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            assert link.wait_until(lambda s: not s.link_up, 5)
            assert link.snapshot().link_losses == 1
            proc = start_sitl(base)
            assert link.wait_until(lambda s: s.link_up, 10)
            assert link.snapshot().link_losses == 1
    finally:
        stop_process(proc)


@pytest.mark.timeout(60)
def test_signed_links(tmp_path: Path) -> None:
    secret = os.urandom(32)
    keyfile = tmp_path / "fleet.key"
    keyfile.write_text(secret.hex())
    base = free_port()
    proc = start_sitl(base, "--signing-key", str(keyfile))
    try:
        with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}", signing_key=SigningKey(secret))) as good:
            assert good.wait_until(lambda s: s.link_up, 10)
            assert good.arm().ok
            assert good.arm(False).ok
        with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}",
                                    signing_key=SigningKey(os.urandom(32)))) as wrong:
            # Heartbeats pass unsigned (as on PX4); commands with the wrong key are dropped.
            assert wrong.wait_until(lambda s: s.link_up, 10)
            out = wrong.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), retries=1, timeout_s=0.3)
            assert out.result is None and out.name == "TIMEOUT"
            assert not wrong.snapshot().armed
    finally:
        stop_process(proc)


def test_non_finite_setpoint_is_refused(vehicle) -> None:
    base, _ = vehicle
    with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}")) as link:
        with pytest.raises(ValueError, match="non-finite"):
            link.send_setpoint(Setpoint(pos_enu=(0.0, np.nan, 1.0)))
        assert link.snapshot().setpoints_sent == 0
