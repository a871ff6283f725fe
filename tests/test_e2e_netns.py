"""A multi-host rehearsal on one machine: every host at its own address, vehicle clocks offset.

What is rehearsed. docs/architecture.md draws the system as separate processes talking
MAVLink over UDP (one offboard link per vehicle) and Zenoh over TCP (every node to one
router); in the field each vehicle is a host of its own and the ground station another. The
other end-to-end tests run every process on loopback, where every address is 127.0.0.1 and
nothing says a link would work between hosts. Here each host gets its own Linux network
namespace (``tests/netns.py``): one for the ground station (``gcs serve``, the Zenoh router,
the impairing relay ``radswarm_tools.impair``) and one per vehicle (a ``sitl-sim --vehicles 1
--sysid K`` each, the same ``--target-epoch``), vehicle K joined to the ground by a veth pair
on ``10.77.K.0/24`` (ground ``.1``, vehicle ``.2``). Vehicle K's offboard link goes to the
relay on ``10.77.K.1:14540+K-1``, which forwards it to ``gcs serve``'s ``udpin`` on
``10.77.K.1:24540+K-1`` (the ground station bound to the interface facing that vehicle, as on a
field network) and carries the replies back; its Zenoh session goes through the relay's TCP
link on ``10.77.K.1:7448`` to the router on the ground's loopback, where ``gcs serve`` reaches
it directly (the second run's ports are 100 higher). The relay adds 5 ms +- 2 ms of delay each
way, seeded, no loss: the links are not loopback-perfect, and no loss blurs the comparison below.

The mission is flown twice, vehicle clocks at 0 s, then 5 s ahead of the ground's
(``sitl-sim --clock-offset 5``). docs/architecture.md ("Frames and units", clocks) puts count
batches on the sender's clock, and the station refuses a batch ending in its future; on a field
network the hosts' clocks do not agree, so the station maps each vehicle's time to its own
(MAVLink TIMESYNC and SYSTEM_TIME). The offset run must decide as the 0 s run does: the same
decision, the same LRT statistic within ``STAT_REL_TOL``, no batch refused as ``future`` and no more gaps.

Why the comparison can be tight, and how tight. The target is cold (``--cold``) and with
``SIM_SEED`` no background count falls in the first 90 s of simulated time, so the statistic is
the LRT's drift alone, -beta * sum((mu_bar - 1) * dt) over the window's batches (mu of eq. 2c): a
function of the distances at which the station places the detectors. The target stands still
at the origin of the paper's world (``STATIC_TARGET``, 2.5 m from the spawn points) and the
vehicles come up together (``gcs serve`` starts once every simulator is up). The window opens
once the team holds its formation (``planner.window_opens = "formation"``), designed at the fixed
tracking margin (``safety.earn_margin = false``), so every run flies the same formation through
the window and the statistic is nearly a constant of the configuration: one batch of the ~600
missing moves it by ~0.2 %. ``STAT_REL_TOL`` is taken
from measured runs (its docstring). The decision is "not_radioactive" at the deadline
(``SOURCE_A``, ``sequential = false``).

The test also checks that the namespaces were not bypassed: the relay carried traffic both ways
on each vehicle's own links, the kernel's counters of each vehicle's veth saw at least what the
relay exchanged with that vehicle, ``gcs serve`` answered each vehicle at that vehicle's
ground-side address, and each vehicle pinned the relay there.

Needs root (CAP_NET_ADMIN) and iproute2's ``ip``; without them it skips, saying why. Every
wait is on a condition with a time limit; every process is stopped and every namespace
deleted in finalizers, also when the test fails.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from conftest import wait_for
from netns import Child, NetnsUnavailableError, Topology

from protocol.topics import DecodeError, Detection, Formation, decode

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
N = 3
NET = 77
"""Vehicle K's veth pair is on 10.NET.K.0/24."""
RUN_PORT_STRIDE = 100
"""Run i's ports are the ones below plus i times this: the first run's ``gcs serve`` may still
be stopping (its landing commands timing out) while the second starts, and must reach neither
the second run's relay nor its router."""
RELAY_MAV_PORT = 14540
"""The relay listens for vehicle K's offboard link on its ground address, this port + K - 1."""
GCS_MAV_PORT = 24540
"""``gcs serve`` listens for vehicle K (from the relay) on its ground address, this port + K - 1."""
ROUTER_PORT = 7447
"""The Zenoh router, on the ground namespace's loopback."""
RELAY_ZENOH_PORT = 7448
"""The relay's TCP link to the router, on each vehicle's ground address."""
SIM_SEED = 2
"""Its detectors draw no background count in the first 90 s of simulated time (0.1 s batches of
Poisson(beta * 0.1)), so both windows hold none and the statistic is the LRT's drift alone."""
RELAY_SEED = 7
RELAY_DELAY_S = 0.005
RELAY_JITTER_S = 0.002
CLOCK_OFFSETS_S = (0.0, 5.0)
DEADLINE_S = 20.0
SOURCE_A = 5e5
"""The source the LRT tests for (``detection.a``; configs/sim.toml: 1.7e4, ~5 uCi). A cold window
ends "not_radioactive" only with a PMD bound within ``detection.max_pmd`` (0.05), else
"inconclusive"; for configs/sim.toml's source ``gcs plan`` gives 64 s for that bound, for this
one (~150 uCi) 1.6 s of the formation held, so a short window reaches it and the test stays
short.
The simulator is cold: this changes the hypothesis, not the counts."""
STATIC_TARGET = """
[target]
start = [0.0, 0.0]
heading_rad = 0.0
noise_pos_m = 0.0
noise_vel_m_s = 0.0

[[target.phases]]
duration_s = inf
speed_m_s = 0.0
turn_rate_rad_s = 0.0
"""
"""The target, standing still 2.5 m from the first three spawn points, 3.2 m clear of every box."""
STAT_REL_TOL = 0.05
"""The two runs' statistics differ by at most this fraction of the larger: the same formation
around the same standing target gathers the same evidence (measured pairs: 0.7 %). A lost or
refused batch is caught by the gap and refusal checks besides."""


@pytest.fixture
def topology() -> Iterator[Topology]:
    try:
        topo = Topology.create(N, net=NET)
    except NetnsUnavailableError as exc:
        pytest.skip(f"no network namespaces here: {exc}")
    try:
        yield topo
    finally:
        topo.destroy()


@dataclass(frozen=True)
class Ports:
    """Run ``run``'s ports (``RUN_PORT_STRIDE``)."""

    run: int

    def relay_mav(self, k: int) -> int:
        return RELAY_MAV_PORT + RUN_PORT_STRIDE * self.run + k - 1

    def gcs_mav(self, k: int) -> int:
        return GCS_MAV_PORT + RUN_PORT_STRIDE * self.run + k - 1

    @property
    def router(self) -> int:
        return ROUTER_PORT + RUN_PORT_STRIDE * self.run

    @property
    def relay_zenoh(self) -> int:
        return RELAY_ZENOH_PORT + RUN_PORT_STRIDE * self.run


def _scenario(path: Path) -> Path:
    """The paper's world (protocol/worlds/paper.toml) with ``STATIC_TARGET`` for its target."""
    text = (ROOT / "protocol" / "worlds" / "paper.toml").read_text()
    head, target, rest = text.partition("\n[target]\n")
    _, obstacles, tail = rest.partition("\n[[obstacles]]\n")
    assert target and obstacles and head.count('name = "paper"\n') == 1
    head = head.replace('name = "paper"\n', 'name = "paper-static"\n')
    path.write_text(head + STATIC_TARGET + obstacles + tail)
    return path


def _config(path: Path, topo: Topology, ports: Ports, scenario: Path) -> Path:
    """configs/sim.toml for this topology: each vehicle's link on its ground address, the router on
    the ground's loopback, the static world, a short window for a stronger source (``SOURCE_A``)."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    edits = {'scenario = "paper"': f'scenario = "{scenario}"',
             'endpoints = ["tcp/127.0.0.1:7447"]': f'endpoints = ["tcp/127.0.0.1:{ports.router}"]',
             "deadline_s = 50.0": f"deadline_s = {DEADLINE_S}",
             "a = 1.7e4 ": f"a = {SOURCE_A:g} ",
             # The deadline rule only: the sequential one would decide "not_radioactive" a few
             # seconds into the formation, where the statistic crosses its bound, whatever the run.
             "sequential = true": "sequential = false",
             # Fixed margins: margins earned in real time follow the tracking errors each run
             # happens to show, and a margin that moves re-shapes the formation inside the window;
             # the two runs are to differ by their clocks alone.
             "earn_margin = true ": "earn_margin = false "}
    for k in range(1, N + 1):
        edits[f'endpoint = "udpin:127.0.0.1:{14540 + k - 1}"'] = \
            f'endpoint = "udpin:{topo.ground_addr(k)}:{ports.gcs_mav(k)}"'
    for old, new in edits.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path.write_text(text)
    return path


def _payloads(router: Child, kind: type[Any]) -> list[Any]:
    """The ``Detection`` or ``Formation`` samples the ground's router has printed so far."""
    suffix = {Detection: "/detection", Formation: "/formation"}[kind]
    out = []
    for e in list(router.events):
        if e.get("key", "").endswith(suffix):
            p = decode(e["payload"].encode(), kind)
            if not isinstance(p, DecodeError):
                out.append(p)
    return out


@dataclass
class Run:
    """One mission's outcome; its ``gcs serve`` and router may still be stopping (``finish``)."""

    offset_s: float
    ports: Ports
    run_dir: Path
    final: Detection
    detections: list[Detection]
    """Every detection sample of the run, in the order published."""
    relay: dict[str, Any]
    """The relay's final counters, by link."""
    veth: dict[int, tuple[int, int]]
    """Packets (received, sent) on the ground side of each vehicle's veth during the run."""
    timings: dict[str, float]
    exit_codes: dict[str, int]
    lingering: dict[str, Child] = field(default_factory=dict)

    def finish(self) -> None:
        """Wait for the lingering processes (killed after a grace); record their exit codes."""
        for name in list(self.lingering):
            self.exit_codes[name] = self.lingering.pop(name).stop(20)

    def log(self, name: str) -> str:
        return (self.run_dir / f"{name}.log").read_text(errors="replace")


def _fly(topo: Topology, run_dir: Path, scenario: Path, run: int, offset_s: float) -> Run:
    """One mission: router, relay, three vehicles and ``gcs serve``, until the decision.

    The vehicles and the relay are stopped before this returns; ``gcs serve`` has been told to
    stop and lingers (landing commands that time out), with the router it publishes to, until
    ``Run.finish``. On any failure every process of the run is stopped here.
    """
    run_dir.mkdir()
    ports = Ports(run)
    py = str(BIN / "python")
    g = topo.ground
    t0 = time.monotonic()
    timings: dict[str, float] = {}
    children: dict[str, Child] = {}
    veth0 = {k: topo.veth_packets(k) for k in range(1, N + 1)}

    def check_alive() -> None:
        for name, c in children.items():
            if not c.alive():
                pytest.fail(f"run {run}: {name} exited early ({c.proc.returncode}):\n{c.text()[-3000:]}")

    handed_over = False
    try:
        children["router"] = Child(topo.exec_argv(g, [py, str(ROOT / "tests" / "netns.py"), "router",
                                                     f"tcp/127.0.0.1:{ports.router}"]),
                                   run_dir / "router.log", json_lines=True)
        links: list[str] = []
        for k in range(1, N + 1):
            a = topo.ground_addr(k)
            links += ["--udp", f"mav{k}={a}:{ports.relay_mav(k)},{a}:{ports.gcs_mav(k)}",
                      "--tcp", f"zen{k}={a}:{ports.relay_zenoh},127.0.0.1:{ports.router}"]
        children["relay"] = Child(topo.exec_argv(g, [
            py, "-m", "radswarm_tools.impair", *links, "--delay", str(RELAY_DELAY_S),
            "--jitter", str(RELAY_JITTER_S), "--seed", str(RELAY_SEED), "--stats", "0.5"]),
            run_dir / "relay.log", json_lines=True)
        for name in ("router", "relay"):
            c = children[name]
            wait_for(lambda c=c: any(e.get("event") == "ready" for e in c.events) or not c.alive(), 30,
                     what=f"run {run}: the {name}'s ready line")
            check_alive()
        # The vehicles first, gcs serve once every one is up: the links then come up together and
        # the vehicles join the team within a second, whatever each simulator's start-up took
        # (up to 5 s apart on a loaded machine, which would leave one out of half the window).
        router = children["router"]
        epoch = f"{time.time():.3f}"
        offset = ["--clock-offset", f"{offset_s:g}"] if offset_s else []
        for k in range(1, N + 1):
            a = topo.ground_addr(k)
            children[f"sitl-{k}"] = Child(topo.exec_argv(topo.vehicles[k - 1], [
                str(BIN / "sitl-sim"), "--vehicles", "1", "--sysid", str(k), "--host", a,
                "--base-port", str(ports.relay_mav(1)), "--zenoh", f"tcp/{a}:{ports.relay_zenoh}",
                "--target-epoch", epoch, "--scenario", str(scenario), "--cold", "--seed", str(SIM_SEED),
                *offset]), run_dir / f"sitl-{k}.log")

        def alive(node: str) -> bool:
            check_alive()
            return any(e.get("alive", "").endswith(f"/alive/{node}") and e["up"] for e in list(router.events))

        for k in range(1, N + 1):
            wait_for(lambda k=k: alive(f"vehicle-{k}"), 60, interval=0.05,
                     what=f"run {run}: vehicle {k}'s liveliness token (through the relay)")
        timings["vehicles_up_s"] = time.monotonic() - t0
        config = _config(run_dir / "netns.toml", topo, ports, scenario)
        children["serve"] = Child(topo.exec_argv(g, [str(BIN / "gcs"), "serve", "--config", str(config),
                                                    "--out", str(run_dir / "out")]), run_dir / "serve.log")

        def team_of_3() -> bool:
            check_alive()
            return any(len(f.sysids) == N for f in _payloads(router, Formation)[-5:])

        wait_for(team_of_3, 60, interval=0.05, what=f"run {run}: a formation of 3")
        timings["formation_s"] = time.monotonic() - t0

        def decided() -> Detection | None:
            check_alive()
            return next((d for d in reversed(_payloads(router, Detection)) if d.decision != "pending"), None)

        final = wait_for(decided, DEADLINE_S + 30, interval=0.05, what=f"run {run}: the decision")
        assert isinstance(final, Detection)
        timings["decision_s"] = time.monotonic() - t0
        # gcs serve is told first, so its loop ends before it sees a vehicle go; its landing
        # commands then time out (the vehicles are gone) while the next run starts.
        children["serve"].send_signal()
        sitls = {f"sitl-{k}": children[f"sitl-{k}"] for k in range(1, N + 1)}
        for c in sitls.values():
            c.send_signal()
        exit_codes = {name: c.stop(10) for name, c in sitls.items()}
        timings["vehicles_stopped_s"] = time.monotonic() - t0
        exit_codes["relay"] = children["relay"].stop(10, sig=signal.SIGTERM)
        relay_final = children["relay"].events[-1] if children["relay"].events else {}
        veth1 = {k: topo.veth_packets(k) for k in range(1, N + 1)}
        timings["relay_stopped_s"] = time.monotonic() - t0
        handed_over = True
    finally:
        for name, c in children.items():
            if not handed_over or name not in ("serve", "router"):
                c.stop(5)
    assert relay_final.get("event") == "stats" and relay_final.get("final"), relay_final
    return Run(offset_s=offset_s, ports=ports, run_dir=run_dir, final=final,
               detections=_payloads(router, Detection), relay=relay_final["links"],
               veth={k: (veth1[k][0] - veth0[k][0], veth1[k][1] - veth0[k][1]) for k in range(1, N + 1)},
               timings=timings, exit_codes=exit_codes,
               lingering={"serve": children["serve"], "router": children["router"]})


def _has_clock_offset() -> bool:
    out = subprocess.run([str(BIN / "sitl-sim"), "--help"], capture_output=True, text=True, timeout=60)
    return "--clock-offset" in out.stdout


def _check_hosts(r: Run, topo: Topology) -> None:
    """Every vehicle's traffic crossed its own veth, through the relay, at its own addresses."""
    serve_log = r.log("serve")
    for k in range(1, N + 1):
        mav, zen = r.relay[f"mav{k}"], r.relay[f"zen{k}"]
        for c in (mav, zen):
            assert c["a_to_b"]["packets_out"] > 0 and c["b_to_a"]["packets_out"] > 0, (r.offset_s, k, c)
            assert c["a_to_b"]["dropped"] == c["b_to_a"]["dropped"] == 0, (r.offset_s, k, c)
        # What the relay read from vehicle K and sent to it crossed K's veth, so vehicle K is
        # not on the ground's host.
        rx, tx = r.veth[k]
        why = (r.offset_s, k, r.veth[k], mav, zen)
        assert rx >= mav["a_to_b"]["packets_in"] + zen["a_to_b"]["packets_in"], why
        assert tx >= mav["b_to_a"]["packets_out"] + zen["b_to_a"]["packets_out"], why
        a = re.escape(topo.ground_addr(k))
        # gcs serve answered vehicle K on K's interface (the relay's side there); vehicle K
        # pinned the relay's port on that address.
        assert re.search(rf"vehicle {k}: answering {a}:\d+", serve_log), serve_log[-3000:]
        sitl_log = r.log(f"sitl-{k}")
        assert re.search(rf"pinned to {a}:{r.ports.relay_mav(k)}\b", sitl_log), sitl_log[-3000:]


@pytest.mark.timeout(240)
def test_three_hosts_decide_alike_with_and_without_a_vehicle_clock_offset(topology: Topology,
                                                                            tmp_path: Path) -> None:
    t_start = time.monotonic()
    if any(CLOCK_OFFSETS_S) and not _has_clock_offset():
        pytest.fail("sitl-sim --help lists no --clock-offset: the vehicle clock offset is not implemented")
    scenario = _scenario(tmp_path / "paper-static.toml")
    runs: list[Run] = []
    try:
        for i, off in enumerate(CLOCK_OFFSETS_S):
            runs.append(_fly(topology, tmp_path / f"run{i}-offset-{off:g}", scenario, i, off))
    finally:
        for r in runs:
            r.finish()
    summary = {"wall_s": round(time.monotonic() - t_start, 1), "runs": [
        {"offset_s": r.offset_s, "statistic": r.final.statistic,
         "decision": r.final.decision,
         "decided_at_s": r.final.decided_at_s, "gaps": r.final.gaps, "refused": r.final.refused,
         "reason": r.final.reason, "exit_codes": r.exit_codes, "veth": r.veth,
         "timings": {k: round(v, 2) for k, v in r.timings.items()}} for r in runs]}
    print(json.dumps(summary))
    for r in runs:
        assert r.final.decision == "not_radioactive", (r.offset_s, r.final)
        assert r.final.statistic < 0.0, summary  # batches entered the LRT: its drift is negative
        assert all(rc == 0 for rc in r.exit_codes.values()), (r.offset_s, r.exit_codes)
        assert r.final.refused.get("future", 0) == 0, summary
        _check_hosts(r, topology)
    base, shifted = runs
    assert shifted.final.decision == base.final.decision, summary
    s0, s1 = (r.final.statistic for r in runs)
    assert abs(s1 - s0) <= STAT_REL_TOL * max(abs(s0), abs(s1)), (s0, s1, summary)
    assert shifted.final.gaps <= base.final.gaps, summary
