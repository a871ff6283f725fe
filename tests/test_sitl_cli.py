"""The ``sitl-sim`` command line: bad arguments, signals, one vehicle alone, Zenoh publishing."""

from __future__ import annotations

import itertools
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import free_port, wait_for
from sitl_helpers import SITL, SitlProcess, heartbeat_of, recv_until

from protocol.frames import ned_to_enu
from protocol.session import open_session, session_config
from protocol.topics import CountBatch, FleetKeys, TargetTrack, decode
from protocol.world import load_scenario
from sitl_sim.lockstep import resolve_spawns
from sitl_sim.params import decode_wire


def run_all(argvs: list[list[str]], timeout: float = 30) -> list[subprocess.CompletedProcess[str]]:
    """Run several short sitl-sim invocations at once (each exits on its own)."""
    procs = [subprocess.Popen([SITL, *a], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              stdin=subprocess.DEVNULL) for a in argvs]
    out = []
    try:
        for a, p in zip(argvs, procs, strict=True):
            so, se = p.communicate(timeout=timeout)
            out.append(subprocess.CompletedProcess([SITL, *a], p.returncode, so, se))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)
    return out


@pytest.mark.timeout(90)
def test_bad_arguments_exit_2_naming_the_option(tmp_path: Path) -> None:
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[workspace]\nmin = [0, 0, 0]\nmax = [-1, 1, 1]\n")
    short_key = tmp_path / "short.key"
    short_key.write_bytes(b"\x01" * 7)
    cases = [
        ("--vehicles", ["--vehicles", "0"]),
        ("--vehicles", ["--vehicles", "255"]),
        ("--sysid", ["--vehicles", "3", "--sysid", "253"]),
        ("--scenario", ["--scenario", "no-such-world"]),
        ("workspace.min/max", ["--scenario", str(bad_toml)]),
        ("does not exist", ["--signing-key", str(tmp_path / "missing.key")]),
        ("holds 7 bytes", ["--signing-key", str(short_key)]),
        ("--fleet", ["--fleet", "bad/name"]),
        ("--base-port", ["--base-port", "70000"]),
        ("--base-port", ["--base-port", "65535", "--vehicles", "3"]),
        ("No such option", ["--warp-speed"]),
    ]
    results = run_all([argv for _, argv in cases])
    for (needle, argv), r in zip(cases, results, strict=True):
        assert r.returncode == 2, (argv, r.stdout, r.stderr)
        text = " ".join((r.stderr + r.stdout).split())
        assert needle in text or needle.replace("-", "") in text, (argv, text)


@pytest.mark.timeout(30)
def test_help_lists_the_options() -> None:
    (r,) = run_all([["--help"]])
    assert r.returncode == 0
    for opt in ("--vehicles", "--base-port", "--gcs-port", "--host", "--scenario", "--signing-key", "--fleet",
                "--cold", "--seed", "--sysid", "--zenoh"):
        assert opt in r.stdout


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_cleanly_within_2_s(sig: int) -> None:
    with SitlProcess(2, listen_gcs=False) as sitl:
        for k in range(2):
            assert heartbeat_of(sitl.conns[k], k + 1, timeout=15) is not None
        assert sitl.proc is not None
        sitl.proc.send_signal(sig)
        try:
            code = sitl.proc.wait(2.0)
        except subprocess.TimeoutExpired:
            pytest.fail(f"sitl-sim still running 2 s after signal {sig}")
        assert code == 0
        assert "stopped:" in sitl.stderr()


@pytest.mark.timeout(60)
def test_a_shard_of_the_fleet_with_its_sysids_and_no_router() -> None:
    # sysids 4 and 5 of a fleet (another process would run 1..3): their ports and spawn points are
    # those of the fleet's vehicles 4 and 5. The Zenoh endpoint has no router behind it: the
    # vehicles fly anyway, and still stop at once.
    nobody = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    args = ["--sysid", "4", "--host", "localhost", "--cold"]
    spawns = resolve_spawns(load_scenario("paper"), 5)
    with SitlProcess(2, first_sysid=4, args=args, listen_gcs=True, zenoh=[nobody]) as sitl:
        for k, sysid in enumerate((4, 5)):
            c = sitl.conns[k]
            assert sitl.port(k) == sitl.base_port + sysid - 1
            assert heartbeat_of(c, sysid, timeout=15) is not None
            assert heartbeat_of(sitl.gcs, sysid, timeout=5) is not None
            c.mav.param_request_read_send(sysid, 1, b"MAV_SYS_ID", -1)
            pv = recv_until(c, "PARAM_VALUE", lambda m: m.param_id == "MAV_SYS_ID", timeout=3)
            assert pv is not None and decode_wire(pv.param_value, pv.param_type) == sysid
            lpn = recv_until(c, "LOCAL_POSITION_NED", timeout=3)
            assert lpn is not None
            at_enu = ned_to_enu((lpn.x, lpn.y, lpn.z))  # the fleet frame, the same for every shard
            np.testing.assert_allclose(at_enu[:2], spawns[sysid - 1][:2], atol=0.05)
        c = sitl.conns[0]
        c.mav.param_request_read_send(1, 1, b"MAV_SYS_ID", -1)   # nobody is sysid 1 here
        assert recv_until(c, "PARAM_VALUE", timeout=0.7) is None
        assert sitl.proc is not None
        sitl.proc.send_signal(signal.SIGINT)
        assert sitl.proc.wait(2.0) == 0


@pytest.fixture
def router() -> Iterator[tuple[str, Any]]:
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with open_session(session_config("router", listen=[ep], connect=[])) as s:
        yield ep, s


@pytest.mark.timeout(60)
def test_counts_and_target_track_on_zenoh(router: tuple[str, Any]) -> None:
    ep, session = router
    keys = FleetKeys("clitest")
    counts: list[CountBatch] = []
    tracks: list[TargetTrack] = []
    errors: list[object] = []

    def on_counts(sample: Any) -> None:
        d = decode(sample.payload.to_bytes(), CountBatch)
        (counts if isinstance(d, CountBatch) else errors).append(d)

    def on_track(sample: Any) -> None:
        d = decode(sample.payload.to_bytes(), TargetTrack)
        (tracks if isinstance(d, TargetTrack) else errors).append(d)

    subs = [session.declare_subscriber(keys.counts(), on_counts),
            session.declare_subscriber(keys.target_track, on_track)]
    try:
        with SitlProcess(2, zenoh=[ep], args=["--fleet", "clitest", "--seed", "3"], listen_gcs=False) as sitl:
            wait_for(lambda: len({b.sysid for b in counts}) == 2 and sum(b.sysid == 1 for b in counts) >= 15
                     and len(tracks) >= 30, 20, what="counts of both vehicles and the target track")
            alive = session.liveliness().get(keys.alive())
            tokens = [str(r.ok.key_expr) for r in alive if r.ok is not None]
            assert sitl.proc is not None
            sitl.proc.send_signal(signal.SIGTERM)
            assert sitl.proc.wait(2.0) == 0
    finally:
        for s in subs:
            s.undeclare()
    assert not errors
    assert sorted(tokens) == sorted([keys.alive("tracker"), keys.alive("vehicle-1"), keys.alive("vehicle-2")])
    now = time.time()
    for sysid in (1, 2):
        mine = [b for b in counts if b.sysid == sysid]
        seqs = [b.seq for b in mine]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a gap or reordering in the count batches"
        for a, b in itertools.pairwise(mine):
            assert b.t0 == pytest.approx(a.t1, abs=1e-6)     # contiguous intervals
        assert all(b.t1 - b.t0 == pytest.approx(0.1, abs=1e-6) for b in mine)   # 10 Hz
        assert all(abs(b.t1 - now) < 30 for b in mine)        # Unix time, not simulated time
        assert all(b.cross_section_m2 == pytest.approx(2.77e-6) for b in mine)
    dts = [b.t - a.t for a, b in itertools.pairwise(tracks)]
    assert max(dts) <= 0.05 + 1e-6                          # >= 20 Hz by the sender's clock
    assert all(abs(t.t - now) < 30 for t in tracks)
    assert all(t.pos_enu[2] == 0.0 for t in tracks)       # a ground vehicle
