"""Linux network namespaces joined by veth pairs: several hosts' addresses on one machine.

``Topology.create(n)`` makes one namespace for the ground station and one per vehicle
``K = 1..n``, each vehicle joined to the ground by a veth pair of its own on the private
/24 ``10.<net>.K.0``: ``10.<net>.K.1`` on the ground side (interface ``vK``), ``10.<net>.K.2``
on the vehicle side (interface ``gnd``); ``lo`` is up in every namespace. The interfaces are
created inside their namespaces, and the names carry the process id and a counter, so two
runs on one machine never collide. It needs root (CAP_NET_ADMIN) and iproute2's ``ip``;
without them it raises ``NetnsUnavailableError`` with the reason, after undoing what it made.
``destroy()`` deletes every namespace (their veths go with them); it never raises.

``Child`` is a process started in a namespace (``ip netns exec NAME ...``, which execs the
command, so the pid is the command's own), its stdout either a log file or JSON lines read on
a thread.

Run as a script, ``python tests/netns.py router ENDPOINT...`` is a Zenoh router listening on
the endpoints that prints ``{"event": "ready"}`` once it listens, then every sample of
``radswarm/<fleet>/detection`` and ``.../formation`` as ``{"key", "payload"}`` and every
liveliness token of ``.../alive/*`` that comes or goes as ``{"alive": KEY, "up": BOOL}``
(``--fleet``, default ``default``), one JSON line each, until SIGINT or SIGTERM: the test's
eyes inside the ground namespace, which its own process is not in.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

__all__ = ["Child", "NetnsUnavailableError", "Topology"]

_IP_TIMEOUT_S = 10.0
_counter = itertools.count()


class NetnsUnavailableError(RuntimeError):
    """Namespaces or veth pairs cannot be made here (not root, no CAP_NET_ADMIN, no ``ip``)."""


def _ip(*args: str) -> str:
    """Run ``ip ARGS``; its stdout, or ``subprocess.CalledProcessError`` with its stderr."""
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=_IP_TIMEOUT_S)
    if out.returncode != 0:
        raise subprocess.CalledProcessError(out.returncode, ["ip", *args], out.stdout, out.stderr)
    return out.stdout


@dataclass
class Topology:
    """A ground namespace and ``n`` vehicle namespaces, a veth pair between the ground and each."""

    n: int
    net: int
    tag: str
    ground: str = ""
    vehicles: list[str] = field(default_factory=list)
    _made: list[str] = field(default_factory=list)

    @classmethod
    def create(cls, n: int, net: int = 77) -> Topology:
        """Make the namespaces and veths; ``NetnsUnavailableError`` (the reason) if this machine cannot."""
        if shutil.which("ip") is None:
            raise NetnsUnavailableError("no 'ip' command (iproute2) on PATH")
        tag = f"rsw{os.getpid()}x{next(_counter)}"
        topo = cls(n=n, net=net, tag=tag, ground=f"{tag}-gcs",
                   vehicles=[f"{tag}-v{k}" for k in range(1, n + 1)])
        try:
            for ns in (topo.ground, *topo.vehicles):
                _ip("netns", "add", ns)
                topo._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for k, ns in enumerate(topo.vehicles, start=1):
                _ip("link", "add", f"v{k}", "netns", topo.ground, "type", "veth",
                    "peer", "name", "gnd", "netns", ns)
                _ip("-n", topo.ground, "addr", "add", f"{topo.ground_addr(k)}/24", "dev", f"v{k}")
                _ip("-n", ns, "addr", "add", f"{topo.vehicle_addr(k)}/24", "dev", "gnd")
                _ip("-n", topo.ground, "link", "set", f"v{k}", "up")
                _ip("-n", ns, "link", "set", "gnd", "up")
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
            topo.destroy()
            detail = exc.stderr.strip() if isinstance(exc, subprocess.CalledProcessError) else str(exc)
            cmd = " ".join(exc.cmd) if isinstance(exc, subprocess.CalledProcessError) else "ip"
            raise NetnsUnavailableError(f"'{cmd}' failed (uid {os.geteuid()}; namespaces and veths need root "
                                        f"or CAP_NET_ADMIN): {detail}") from exc
        return topo

    def ground_addr(self, k: int) -> str:
        """The ground namespace's address on vehicle ``k``'s veth."""
        return f"10.{self.net}.{k}.1"

    def vehicle_addr(self, k: int) -> str:
        """Vehicle ``k``'s own address."""
        return f"10.{self.net}.{k}.2"

    def veth_packets(self, k: int) -> tuple[int, int]:
        """Packets (received, sent) on the ground side of vehicle ``k``'s veth, by the kernel's counters."""
        (info,) = json.loads(_ip("-j", "-s", "-n", self.ground, "link", "show", "dev", f"v{k}"))
        stats = info["stats64"]
        return int(stats["rx"]["packets"]), int(stats["tx"]["packets"])

    def exec_argv(self, ns: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside namespace ``ns``."""
        return ["ip", "netns", "exec", ns, *argv]

    def destroy(self) -> None:
        """Kill what still runs in the namespaces (only what this test started can be there), then
        delete every namespace made (their veth pairs with them); never raises."""
        while self._made:
            ns = self._made.pop()
            with contextlib.suppress(subprocess.SubprocessError, OSError, ValueError):
                for pid in _ip("netns", "pids", ns).split():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(int(pid), signal.SIGKILL)
            with contextlib.suppress(subprocess.SubprocessError, OSError):
                _ip("netns", "del", ns)


class Child:
    """A process run in a namespace: stdout to ``log`` (stderr too), or JSON lines into ``events``.

    With ``json_lines``, stdout is read on a thread into ``events`` (and copied to ``log`` with the
    suffix ``.jsonl``) and stderr goes to ``log``.
    """

    def __init__(self, argv: Sequence[str], log: Path, *, json_lines: bool = False) -> None:
        self.log = log
        self.events: list[dict[str, Any]] = []
        self._log: IO[bytes] = open(log, "wb")  # noqa: SIM115 - closed in stop()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            list(argv), env=env, stdout=subprocess.PIPE if json_lines else self._log,
            stderr=self._log if json_lines else subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self._signalled = False
        self._reader: threading.Thread | None = None
        if json_lines:
            self._reader = threading.Thread(target=self._read, daemon=True)
            self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        with open(self.log.with_suffix(".jsonl"), "wb") as copy:
            for line in self.proc.stdout:
                copy.write(line)
                with contextlib.suppress(ValueError):
                    self.events.append(json.loads(line))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        """What the process logged so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log.read_text(errors="replace")

    def send_signal(self, sig: int = signal.SIGINT) -> None:
        """Send ``sig`` if the process still runs."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self._signalled = True

    def stop(self, grace_s: float = 10.0, sig: int = signal.SIGINT) -> int:
        """Signal the process (unless ``send_signal`` did), kill it if it has not exited after
        ``grace_s``; its exit code."""
        if self.proc.poll() is None:
            if not self._signalled:
                self.proc.send_signal(sig)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if self._reader is not None:
            self._reader.join(5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log.close()
        return self.proc.returncode


def _router_main(argv: Sequence[str]) -> int:
    import argparse

    import zenoh

    from protocol.session import open_session, session_config
    from protocol.topics import FleetKeys

    p = argparse.ArgumentParser(prog="netns.py router")
    p.add_argument("listen", nargs="+")
    p.add_argument("--fleet", default="default")
    args = p.parse_args(argv)
    keys = FleetKeys(args.fleet)
    lock = threading.Lock()
    stop = threading.Event()

    def emit(obj: dict[str, Any]) -> None:
        with lock:
            sys.stdout.write(json.dumps(obj) + "\n")
            sys.stdout.flush()

    def on_sample(sample: Any) -> None:
        emit({"key": str(sample.key_expr), "payload": sample.payload.to_bytes().decode(errors="replace")})

    def on_alive(sample: Any) -> None:
        emit({"alive": str(sample.key_expr), "up": sample.kind == zenoh.SampleKind.PUT})

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    with open_session(session_config("router", connect=(), listen=tuple(args.listen))) as session:
        subs = [session.declare_subscriber(k, on_sample) for k in (keys.detection, keys.formation)]
        subs.append(session.liveliness().declare_subscriber(keys.alive("*"), on_alive, history=True))
        emit({"event": "ready"})
        stop.wait()
        for sub in subs:
            sub.undeclare()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] != ["router"]:
        sys.exit("usage: python tests/netns.py router ENDPOINT... [--fleet NAME]")
    sys.exit(_router_main(sys.argv[2:]))
