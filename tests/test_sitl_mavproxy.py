"""MAVProxy, started by the test with commands on its stdin: sees the heartbeat, arms, changes mode.

MAVProxy's ``--cmd`` runs before the first heartbeat, so commands go on stdin once
MAVProxy has reported the vehicle. What MAVProxy prints is cross-checked on the
vehicle's GCS link with pymavlink.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from conftest import wait_for
from sitl_helpers import SitlProcess, heartbeat_of

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


@pytest.mark.timeout(90)
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxy_sees_heartbeat_arms_and_sets_mode(tmp_path: Path) -> None:
    with SitlProcess(1, listen_offboard=False, listen_gcs=True) as sitl:
        mp = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{sitl.port(0)}", "--nowait",
             f"--state-basedir={tmp_path}", "--default-modules=cmdlong,arm,mode"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
        lines: list[str] = []

        def read() -> None:
            assert mp.stdout is not None
            for line in mp.stdout:
                lines.append(line.rstrip())

        reader = threading.Thread(target=read, daemon=True)
        reader.start()

        def saw(text: str) -> bool:
            return any(text in line for line in lines)

        def say(command: str) -> None:
            assert mp.stdin is not None
            mp.stdin.write(command + "\n")
            mp.stdin.flush()

        try:
            wait_for(lambda: saw("Detected vehicle 1:1"), 20, what="MAVProxy to detect the vehicle")
            wait_for(lambda: saw("Mode LOITER"), 10, what="MAVProxy to decode the PX4 mode")
            say("arm throttle")
            wait_for(lambda: saw("COMPONENT_ARM_DISARM: ACCEPTED"), 10, what="the arm ACK in MAVProxy")
            wait_for(lambda: saw("ARMED"), 10, what="MAVProxy to report ARMED")
            assert heartbeat_of(sitl.gcs, 1, lambda i: i.armed, timeout=5) is not None
            say("long DO_SET_MODE 1 4 2")   # PX4 AUTO.TAKEOFF ("mode POSCTL" is broken for PX4 in MAVProxy)
            wait_for(lambda: saw("DO_SET_MODE: ACCEPTED"), 10, what="the DO_SET_MODE ACK in MAVProxy")
            wait_for(lambda: saw("Mode TAKEOFF"), 10, what="MAVProxy to report TAKEOFF")
            assert heartbeat_of(sitl.gcs, 1, lambda i: i.mode in ("AUTO.TAKEOFF", "AUTO.LOITER") and i.armed,
                                timeout=5) is not None
            say("long DO_SET_MODE 1 4 6")   # AUTO.LAND
            wait_for(lambda: saw("Mode LAND"), 20, what="MAVProxy to report LAND")
            assert heartbeat_of(sitl.gcs, 1, lambda i: i.mode == "AUTO.LAND", timeout=5) is not None
        finally:
            with contextlib.suppress(OSError, ValueError):
                assert mp.stdin is not None
                mp.stdin.close()
            mp.terminate()
            try:
                mp.wait(3)
            except subprocess.TimeoutExpired:
                mp.kill()
                mp.wait(5)
            reader.join(5)
