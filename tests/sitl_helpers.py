"""Helpers for the sitl-sim tests: start ``sitl-sim`` on free ports, always stop it; read its link stats.

``SitlProcess`` is a context manager: it picks free UDP ports for the offboard
links (``base_port + i``) and the GCS link, binds pymavlink listeners on them
*before* starting the process (so no early packet is lost), and on exit sends
SIGINT, waits, and kills the process if it has not stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import pytest
from conftest import free_port
from ports import free_base

from protocol.mavlink import connect, decode_heartbeat, mavlink

SITL = str(Path(sys.executable).with_name("sitl-sim"))


class SitlProcess:
    """``sitl-sim`` as a subprocess with pymavlink listeners on its offboard links.

    ``conns[i]`` listens where vehicle i sends its offboard link (``udpin``);
    ``gcs`` (if ``listen_gcs``) where every vehicle sends its GCS link. Extra
    command-line arguments go in ``args``.
    """

    def __init__(self, vehicles: int = 1, *, args: Sequence[str] = (), listen_gcs: bool = True,
                 listen_offboard: bool = True, first_sysid: int = 1, zenoh: Sequence[str] = ("none",),
                 signing: Callable[[Any], Any] | None = None) -> None:
        self.vehicles = vehicles
        self.first_sysid = first_sysid
        self.base_port = free_base(first_sysid - 1 + vehicles) - (first_sysid - 1)
        self.gcs_port = free_port()
        self.args = list(args)
        self.zenoh = list(zenoh)
        self.listen_gcs = listen_gcs
        self.listen_offboard = listen_offboard
        self.signing = signing
        self.conns: list[Any] = []
        self.gcs: Any = None
        self.proc: subprocess.Popen[str] | None = None
        self.stderr_path: Path | None = None
        self._stderr_file: Any = None

    def port(self, k: int) -> int:
        return self.base_port + self.first_sysid - 1 + k

    def command(self) -> list[str]:
        cmd = [SITL, "--vehicles", str(self.vehicles), "--base-port", str(self.base_port),
               "--gcs-port", str(self.gcs_port)]
        for z in self.zenoh:
            cmd += ["--zenoh", z]
        return cmd + self.args

    def __enter__(self) -> SitlProcess:
        try:
            if self.listen_offboard:
                for k in range(self.vehicles):
                    c = connect(f"udpin:127.0.0.1:{self.port(k)}")
                    self.conns.append(c)
            if self.listen_gcs:
                self.gcs = connect(f"udpin:127.0.0.1:{self.gcs_port}")
            if self.signing is not None:
                for c in [*self.conns, *([self.gcs] if self.gcs else [])]:
                    self.signing(c)
            self._stderr_file = tempfile.NamedTemporaryFile("w+", prefix="sitl-stderr-", suffix=".log",
                                                            delete=False)
            self.stderr_path = Path(self._stderr_file.name)
            self.proc = subprocess.Popen(self.command(), stdout=subprocess.PIPE, stderr=self._stderr_file,
                                         stdin=subprocess.DEVNULL, text=True)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def stop(self, sig: int = signal.SIGINT, timeout: float = 5.0) -> int | None:
        """Signal the process, wait up to ``timeout`` s, kill it if still running; its return code."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def stderr(self) -> str:
        if self.stderr_path is None:
            return ""
        return self.stderr_path.read_text(errors="replace")

    def link_stats(self) -> dict[str, dict[str, Any]]:
        """The per-link counters the process logs when it stops (``link-stats {json}`` lines)."""
        out = {}
        for line in self.stderr().splitlines():
            _, sep, rest = line.partition("link-stats ")
            if sep:
                d = json.loads(rest)
                out[d["name"]] = d
        return out

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        finally:
            if self.proc is not None and self.proc.stdout is not None:
                self.proc.stdout.close()
            for c in self.conns:
                c.close()
            if self.gcs is not None:
                self.gcs.close()
            if self._stderr_file is not None:
                self._stderr_file.close()
                if self.stderr_path is not None:
                    with contextlib.suppress(OSError):
                        self.stderr_path.unlink()


# --------------------------------------------------------------------------- pymavlink helpers


def recv_until(conn: Any, types: str | Iterable[str], cond: Callable[[Any], bool] = lambda m: True,
               timeout: float = 5.0, each: Callable[[], None] | None = None) -> Any:
    """First message of ``types`` from ``conn`` that satisfies ``cond`` within ``timeout`` s, else None.

    ``each`` runs every ~20 ms while waiting (to keep streaming setpoints, for instance).
    """
    tlist = [types] if isinstance(types, str) else list(types)
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        if each is not None:
            each()
        m = conn.recv_match(type=tlist, blocking=True, timeout=min(left, 0.02))
        if m is not None and cond(m):
            return m
    return None


def heartbeat_of(conn: Any, sysid: int, cond: Callable[[Any], bool] = lambda i: True, timeout: float = 5.0,
                 each: Callable[[], None] | None = None) -> Any:
    """Decoded HEARTBEAT (``HeartbeatInfo``) of ``sysid`` (compid 1) satisfying ``cond``, else None."""
    def ok(m: Any) -> bool:
        return m.get_srcSystem() == sysid and m.get_srcComponent() == 1 and bool(cond(decode_heartbeat(m)))

    m = recv_until(conn, "HEARTBEAT", ok, timeout, each)
    return None if m is None else decode_heartbeat(m)


def ack_of(conn: Any, command: int, timeout: float = 1.0, each: Callable[[], None] | None = None) -> Any:
    return recv_until(conn, "COMMAND_ACK", lambda m: m.command == command, timeout, each)


def send_command(conn: Any, sysid: int, command: int, params: Sequence[float] = (), compid: int = 1) -> None:
    p = [float(x) for x in params] + [math.nan] * (7 - len(params))
    conn.mav.command_long_send(sysid, compid, command, 0, *p)


def command(conn: Any, sysid: int, cmd: int, params: Sequence[float] = (), timeout: float = 1.0,
            each: Callable[[], None] | None = None) -> int | None:
    """Send COMMAND_LONG (unused params NaN, as MAVSDK) and return the ACK result (None: no ACK)."""
    send_command(conn, sysid, cmd, params)
    ack = ack_of(conn, cmd, timeout, each)
    return None if ack is None else ack.result


def statustexts(conn: Any, pattern: str, timeout: float,
                each: Callable[[], None] | None = None) -> str | None:
    """Reassemble STATUSTEXT (chunked by ``id``) until one containing ``pattern`` arrives; its text."""
    chunks: dict[int, list[str]] = {}
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        m = recv_until(conn, "STATUSTEXT", timeout=min(left, 0.1), each=each)
        if m is None:
            continue
        text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
        if m.id == 0:
            if pattern in text:
                return text
            continue
        parts = chunks.setdefault(m.id, [])
        parts.append(text)
        if len(text) < 50:
            full = "".join(parts)
            del chunks[m.id]
            if pattern in full:
                return full
    return None


MAV = mavlink


T = TypeVar("T")


async def first(gen: AsyncIterator[T], cond: Callable[[T], bool], timeout: float, what: str) -> T:
    """First item of an async stream (a MAVSDK subscription) satisfying ``cond``; fails the test
    after ``timeout`` s, and closes the stream either way."""

    async def scan() -> T:
        async for item in gen:
            if cond(item):
                return item
        raise AssertionError(f"stream ended before {what}")

    try:
        return await asyncio.wait_for(scan(), timeout)
    except TimeoutError:
        pytest.fail(f"timed out after {timeout} s waiting for {what}")
    finally:
        await gen.aclose()


async def connect_autopilot(sdk: Any, port: int, what: str = "MAVSDK found no autopilot") -> Any:
    """MAVSDK ``sdk`` listening on UDP ``port``: the first autopilot it finds (the test fails after 15 s)."""
    await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await sdk.first_autopilot(timeout_s=15.0)
    assert system is not None, what
    return system
