"""Shared test helpers. Tests never hard-code ports: they ask the OS for free ones."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import pytest

from gcs.core.planner import FleetPlanner, PlannerParams
from gcs.service.demo import stop_process
from protocol.world import load_scenario
from sitl_sim import warm_up

__all__ = ["free_port", "stop_process", "wait_for"]


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Compile the numba kernels (or load them from __pycache__) once, before any test runs.

    On a clean clone the first user compiles them, several seconds; without this that would
    be whichever test first starts a sitl-sim or gcs serve, inside its own time limits.
    """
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
