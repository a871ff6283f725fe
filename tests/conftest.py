"""Shared test helpers, and how ``make test`` shares the machine between tests.

Tests never hard-code ports: they ask the OS for free ones.

``make test`` runs the suite on three pytest-xdist workers (``-n 3 --dist loadgroup``) in
three groups, each on a worker of its own. ``mission``: the whole missions (``MISSION_MODULES``:
a real ``gcs serve`` flying real ``sitl-sim`` vehicles to a decision, and ``sitl-sim``'s command
line, whose tests time its reaction to a signal), one after another.
``realtime``: every other test that runs processes, sockets or anything paced by the wall clock.
``offline``: the modules in ``OFFLINE_MODULES``, pure computation, and the few that run processes
or threads whose waits are long next to what they wait for (the dashboard page in a browser, the
formation worker's thread), which balance the groups' times. The workers lower their own
priority by group (``NICE``): a mission's simulator and ground station get the CPU first, so that
a flood test or a solver beside them cannot starve its 100 Hz loop; the realtime tests come next,
the pure ones last. A new module is realtime until it is listed.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import settings

from gcs.core.planner import FleetPlanner, PlannerParams
from gcs.service.demo import stop_process
from protocol.world import load_scenario
from sitl_sim import warm_up

__all__ = ["free_port", "stop_process", "wait_for"]

OFFLINE_MODULES = frozenset({
    "test_architecture", "test_assignment", "test_campaign", "test_certs", "test_cli_help", "test_config",
    "test_count_checks", "test_dashboard_page", "test_detection", "test_docker_files", "test_exact_rule",
    "test_formation", "test_formation_worker",
    "test_fusion", "test_lockstep_run", "test_navigation", "test_payload_decode", "test_plan", "test_planner",
    "test_protocol_frames", "test_protocol_world", "test_reference", "test_report", "test_report_mcap",
    "test_safety", "test_serve", "test_sitl_controller", "test_sitl_detectors", "test_sitl_dynamics",
    "test_sitl_lockstep", "test_sitl_modes_lockstep", "test_sitl_target", "test_station",
})
MISSION_MODULES = frozenset({
    "test_e2e_demo", "test_e2e_failure", "test_e2e_impaired", "test_e2e_mavproxy", "test_e2e_netns",
    "test_e2e_vehicle_loss",
    "test_router_loss", "test_sitl_cli",
})
NICE = {"mission": 0, "realtime": 5, "offline": 10}

# The offline worker runs at lower priority: a per-example deadline would measure the scheduler.
settings.register_profile("suite", deadline=None)
settings.load_profile("suite")


def _group(item: pytest.Item) -> str:
    module = Path(str(item.fspath)).stem
    if module in OFFLINE_MODULES:
        return "offline"
    return "mission" if module in MISSION_MODULES else "realtime"


def pytest_configure(config: pytest.Config) -> None:
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        # The controller compiles the numba kernels into their cache before the workers start,
        # so that the two never compile (and write the cache) at the same time.
        _compile_kernels()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))


_niced = False


def pytest_runtest_setup(item: pytest.Item) -> None:
    global _niced
    # Each group has a worker of its own, so the first test tells the worker's group.
    if not _niced and os.environ.get("PYTEST_XDIST_WORKER"):
        os.nice(NICE[_group(item)])
        _niced = True


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Compile the numba kernels (or load them from __pycache__) once, before any test runs.

    On a clean clone the first user compiles them, several seconds; without this that would
    be whichever test first starts a sitl-sim or gcs serve, inside its own time limits.
    """
    _compile_kernels()


def _compile_kernels() -> None:
    warm_up()
    FleetPlanner(load_scenario("paper"), PlannerParams())


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 that is free right now (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], object], timeout: float, interval: float = 0.01,
             what: str = "condition") -> object:
    """Poll ``cond`` until it returns something truthy; fail the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)
