"""``rates.loop_realtime_priority``: the loop's thread under SCHED_FIFO, or a warning and normal priority.

Real scheduling, no mocks. The grant runs ``gcs.service.serve.serve`` in this process and reads its
threads' policies back from the kernel. The refusal runs ``gcs serve`` as a child process that
the kernel refuses: ``prlimit`` gives it an RTPRIO limit of 0 and, when the tests run as root,
``setpriv`` drops CAP_SYS_NICE.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from conftest import free_port, stop_process, wait_for

from gcs.config import parse_config
from gcs.service.serve import serve
from protocol.session import open_session, session_config

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_RESET_ON_FORK"), reason="Linux scheduling")

BIN = Path(sys.executable).parent


def _config_text(zenoh_ep: str, priority: int) -> str:
    # One vehicle nobody answers for: the loop ticks while its bring-up waits for a heartbeat.
    return (f'[[vehicles]]\nsysid = 1\nendpoint = "udpin:127.0.0.1:{free_port()}"\n\n'
            f'[zenoh]\nendpoints = ["{zenoh_ep}"]\n\n'
            f"[rates]\nloop_realtime_priority = {priority}\n")


def _policy(tid: int) -> int:
    return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK


def _fifo_granted() -> bool:
    granted: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(1))
        except PermissionError:
            granted.append(False)
        else:
            granted.append(True)

    t = threading.Thread(target=probe)  # its own thread: the policy ends with it
    t.start()
    t.join()
    return granted[0]


class _Serving:
    """``serve`` on a thread of its own, as ``gcs serve`` runs it on its main thread.

    ``before`` runs on that thread first; ``after`` holds its (policy, priority) once serve has
    returned; ``errors`` what it raised.
    """

    def __init__(self, priority: int, before: Callable[[], None] = lambda: None) -> None:
        self.zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.cfg = parse_config(_config_text(self.zenoh_ep, priority), where="<realtime>")
        self.stop = threading.Event()
        self.before = before
        self.after: list[tuple[int, int]] = []
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, name="serve")

    def _run(self) -> None:
        try:
            self.before()
            serve(self.cfg, stop=self.stop)
            self.after.append((os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK,
                               os.sched_getparam(0).sched_priority))
        except BaseException as exc:  # reported by the test's thread
            self.errors.append(exc)

    @contextmanager
    def running(self) -> Iterator[int]:
        """Start it (with a Zenoh router to join) and yield the loop thread's native id."""
        with open_session(session_config("router", connect=(), listen=(self.zenoh_ep,))):
            self.thread.start()
            try:
                assert self.thread.native_id is not None
                yield self.thread.native_id
            finally:
                self.stop.set()
                self.thread.join(30)
        assert not self.errors, self.errors
        assert not self.thread.is_alive()


@pytest.mark.timeout(60)
def test_the_loop_thread_runs_fifo_and_what_it_starts_does_not() -> None:
    if not _fifo_granted():
        pytest.skip("this machine grants no SCHED_FIFO (needs CAP_SYS_NICE or an RTPRIO limit)")
    s = _Serving(7)
    with s.running() as loop:
        wait_for(lambda: s.errors or _policy(loop) == os.SCHED_FIFO, 30,
                 what="the loop thread under SCHED_FIFO")
        assert not s.errors, s.errors
        assert os.sched_getparam(loop).sched_priority == 7
        # enumerate() lists a thread before it runs, without its native id yet.
        bring_up = wait_for(
            lambda: next((t.native_id for t in threading.enumerate()
                          if t.name == "bringup-1" and t.native_id is not None), None),
            30, what="vehicle 1's bring-up thread running")
        # Started by the loop's thread after it went FIFO: reset to the normal policy.
        assert _policy(bring_up) == os.SCHED_OTHER
    assert s.after == [(os.SCHED_OTHER, 0)], "priority not restored"


@pytest.mark.timeout(60)
def test_a_thread_already_real_time_is_left_as_it_is(caplog: pytest.LogCaptureFixture) -> None:
    if not _fifo_granted():
        pytest.skip("this machine grants no SCHED_FIFO (needs CAP_SYS_NICE or an RTPRIO limit)")
    # What chrt -f 20 or systemd's CPUSchedulingPolicy= would have set before serve.
    s = _Serving(10, before=lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20)))

    def warned() -> bool:
        return any("already runs real-time" in r.getMessage() for r in caplog.records)

    with s.running() as loop:
        wait_for(lambda: s.errors or warned(), 30, what="the warning that the thread is left as it is")
        assert not s.errors, s.errors
        assert _policy(loop) == os.SCHED_FIFO
        assert os.sched_getparam(loop).sched_priority == 20
    assert s.after == [(os.SCHED_FIFO, 20)]


@pytest.mark.timeout(60)
def test_a_refused_priority_warns_and_the_loop_runs_at_normal_priority(tmp_path: Path) -> None:
    # Both wrappers exec their command, so the child's pid is gcs serve's (its main thread the loop's).
    prlimit = shutil.which("prlimit")
    if prlimit is None:
        pytest.skip("needs prlimit (util-linux) to give gcs serve an RTPRIO limit of 0")
    wrapper = [prlimit, "--rtprio=0:0"]
    if os.geteuid() == 0:
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            pytest.skip("running as root without setpriv (util-linux) to drop CAP_SYS_NICE")
        wrapper += [setpriv, "--inh-caps=-sys_nice", "--bounding-set=-sys_nice"]
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    config = tmp_path / "rt.toml"
    config.write_text(_config_text(zenoh_ep, 10))
    log_path = tmp_path / "serve.log"
    with open_session(session_config("router", connect=(), listen=(zenoh_ep,))), \
            open(log_path, "wb") as log:
        proc = subprocess.Popen([*wrapper, str(BIN / "gcs"), "serve", "--config", str(config)],
                                stdout=log, stderr=subprocess.STDOUT)
        try:
            def logged(text: str) -> bool:
                if proc.poll() is not None:
                    pytest.fail("gcs serve exited:\n" + log_path.read_text()[-3000:])
                return text in log_path.read_text()

            wait_for(lambda: logged("rates.loop_realtime_priority = 10: refused by the system"), 30,
                     interval=0.05, what="the refusal's warning")
            # The loop goes on, at normal priority.
            wait_for(lambda: logged("loop: "), 15, interval=0.1, what="the loop's report")
            assert _policy(proc.pid) == os.SCHED_OTHER
        finally:
            stop_process(proc, 20.0)
