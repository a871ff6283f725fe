"""The dashboard beside a mission: ``gcs dashboard`` as a child process of ``gcs demo`` and ``gcs serve``.

``DashboardChild`` starts ``gcs dashboard`` (``gcs.cli.dashboard_cmd``) with the mission's fleet,
router and, for Foxglove, scenario, and follows its output: the URLs it serves, or the one
``error: ...`` line it exits with. The child is a viewer like any dashboard: its own Zenoh client
session, subscribing only (on ``tls/`` endpoints it shows a ``viewer-<name>`` certificate, which
the router lets publish nothing).

Why a process and not a thread: the ground station's 100 Hz loop shares its process's GIL with
every Python thread in it (``gcs.service.serve`` shortens the switch interval for that reason).
An HTTP server encoding JSON for each browser, and a slow browser's queue, would take GIL time
from the loop; in a process of its own, at a lower priority (nice 10, and never real-time: it
drops a policy inherited from a real-time parent), it takes CPU only when the loop does not want
it, and a crash or a hang there cannot reach the mission. It reads the fleet through the router
like any other viewer, so it needs nothing from the loop.

A dashboard that cannot start (its port in use, no viewer certificate) never stops the mission:
``gcs serve`` logs a WARNING and flies on; ``gcs demo`` prints the warning and flies on. The
child ends with its parent: it stops when its stdin closes, which happens when the parent exits
for any reason, SIGKILL included.
"""

from __future__ import annotations

import contextlib
import logging
import re
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import IO

__all__ = ["NICE", "DashboardChild", "dashboard_args"]

log = logging.getLogger(__name__)

NICE = 10
"""The child's niceness: below the mission's processes, like the formation worker."""
_URL = re.compile(r"^(dashboard|foxglove): ((?:http|ws)://\S+)")


def dashboard_args(*, dashboard: str, foxglove: str, config: Path | None = None,
                   connect: Sequence[str] = (), fleet: str | None = None) -> list[str]:
    """The arguments of ``gcs dashboard`` for a child: the addresses, the source, the hidden options.

    ``config`` gives the fleet, the endpoints, the viewer's credentials (beside its ``zenoh.ca``)
    and the scenario, as ``gcs dashboard --config`` reads them; ``connect`` and ``fleet`` override.
    """
    args = ["--dashboard", dashboard, "--foxglove", foxglove, "--exit-with-stdin", "--nice", str(NICE)]
    if config is not None:
        args += ["--config", str(config)]
    for ep in connect:
        args += ["--connect", ep]
    if fleet is not None:
        args += ["--fleet", fleet]
    return args


class DashboardChild:
    """``gcs dashboard`` with ``args`` as a child process; ``start()``, then ``stop()`` (or a ``with`` block).

    Parameters
    ----------
    args : sequence of str
        ``gcs dashboard``'s arguments (``dashboard_args``).
    servers : int
        How many servers it is to start (HTTP, Foxglove): it is ready once it has printed as many URLs.
    log_path : Path or None
        Where the child's output goes; None: this process's log, at DEBUG.
    warn : bool
        Log a WARNING when the child exits unasked with an error. A caller that reports the
        start-up itself (``wait_ready``) starts with False and sets ``warn`` once it has.

    Attributes
    ----------
    urls : dict
        The URLs the child serves, by server (``dashboard``, ``foxglove``).
    error : str or None
        Why it is not serving: its ``error: ...`` line, or why it did not start.
    """

    def __init__(self, args: Sequence[str], servers: int, log_path: Path | None = None,
                 warn: bool = True) -> None:
        self.args = list(args)
        self.warn = warn
        self.servers = servers
        self.log_path = log_path
        self.urls: dict[str, str] = {}
        self.error: str | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._ready = threading.Event()
        self._stopping = False
        self._reader: threading.Thread | None = None

    def start(self) -> bool:
        """Start the child (not waiting for it); False, with ``error`` set, if it cannot be started."""
        exe = Path(sys.executable).parent / "gcs"
        try:
            self._proc = subprocess.Popen([str(exe), "dashboard", *self.args], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        except OSError as exc:
            self.error = f"cannot start {exe}: {exc.strerror or exc}"
            self._ready.set()
            return False
        out = self.log_path.open("wb") if self.log_path is not None else None
        self._reader = threading.Thread(target=self._read, args=(self._proc, out), name="dashboard-out",
                                        daemon=True)
        self._reader.start()
        return True

    def wait_ready(self, timeout: float) -> bool:
        """Wait until the child serves every server it was asked for, or has exited; whether it serves."""
        self._ready.wait(timeout)
        return len(self.urls) >= self.servers

    def _read(self, proc: subprocess.Popen[bytes], out: IO[bytes] | None) -> None:
        assert proc.stdout is not None
        try:
            for raw in proc.stdout:
                if out is not None:
                    out.write(raw)
                    out.flush()
                line = raw.decode("utf-8", "replace").rstrip()
                if m := _URL.match(line):
                    self.urls[m.group(1)] = m.group(2)
                    log.info("%s", line)
                    if len(self.urls) >= self.servers:
                        self._ready.set()
                elif line.startswith("error: "):
                    self.error = line.removeprefix("error: ")
                elif out is None:
                    log.debug("dashboard: %s", line)
        finally:
            if out is not None:
                out.close()
            code = proc.wait()
            self._ready.set()
            if not self._stopping and (code != 0 or self.error is not None):
                self.error = self.error or f"it exited with code {code}"
                if self.warn:
                    log.warning("dashboard: not serving (%s); the mission flies on without it",
                                self.error)
            elif not self._stopping:  # told to stop by a signal of its own (Ctrl-C reaches the group)
                log.info("dashboard: stopped")

    def stop(self, grace_s: float = 5.0) -> None:
        """Close the child's stdin (it stops itself), and kill it if it has not exited after ``grace_s``."""
        self._stopping = True
        proc = self._proc
        if proc is None:
            return
        if proc.stdin is not None:
            with contextlib.suppress(OSError):  # it has exited already: a broken pipe
                proc.stdin.close()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if self._reader is not None:
            self._reader.join(grace_s)

    def __enter__(self) -> DashboardChild:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
