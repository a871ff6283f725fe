"""Shared test helpers. Tests never hard-code ports: they ask the OS for free ones."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import pytest

from gcs.demo import stop_process

__all__ = ["free_port", "stop_process", "wait_for"]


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
