"""Where a campaign's runs execute: local worker processes, or an existing Dask cluster.

Both are a ``concurrent.futures.Executor``, which is all ``run_campaign`` uses:

- ``local`` (the default): a ``ProcessPoolExecutor`` of K processes started with ``spawn`` (a
  fresh interpreter each, nothing inherited from a process that may hold threads), each
  ignoring Ctrl-C while idle and stopping its run on it (``runner.local_worker_init``); a
  ``KeyboardInterrupt`` out of the ``with`` body (a second Ctrl-C) terminates them;
- ``--scheduler tcp://HOST:PORT``: ``distributed.Client(address).get_executor(pure=False)`` on a
  running ``dask scheduler`` and its ``dask worker`` processes, on this machine or others with
  the same radswarm installed. Every job carries its resolved configuration, so the workers
  need no files. The client connects within ``connect_timeout_s`` or ``CampaignError`` says so;
  with ``workers`` given it also waits that long for so many workers to join.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from gcs.campaign.runner import local_worker_init
from gcs.campaign.store import CampaignError

__all__ = ["ExecutorInfo", "campaign_executor"]


@dataclass(frozen=True)
class ExecutorInfo:
    """What runs the campaign: a one-line description and the number of workers."""

    description: str
    workers: int


@contextmanager
def campaign_executor(scheduler: str | None = None, workers: int | None = None, *,
                      connect_timeout_s: float = 10.0) -> Iterator[tuple[cf.Executor, ExecutorInfo]]:
    """The executor of a campaign (module docstring) and what it is; shut down on exit.

    Raises
    ------
    CampaignError
        ``workers`` < 1, or the scheduler cannot be reached (or gets too few workers) in time.
    """
    if workers is not None and workers < 1:
        raise CampaignError(f"--workers must be at least 1, got {workers}")
    if scheduler is None:
        k = workers or os.cpu_count() or 1
        before = set(multiprocessing.active_children())
        ex = cf.ProcessPoolExecutor(max_workers=k, mp_context=multiprocessing.get_context("spawn"),
                                    initializer=local_worker_init)
        try:
            yield ex, ExecutorInfo(f"{k} local process{'es' if k > 1 else ''}", k)
        except KeyboardInterrupt:
            # A second Ctrl-C: abandon the runs in progress (shutdown would wait for them).
            for p in set(multiprocessing.active_children()) - before:
                p.terminate()
            raise
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        return
    client = _connect(scheduler, connect_timeout_s)
    try:
        if workers is not None:
            try:
                client.wait_for_workers(workers, timeout=connect_timeout_s)
            except TimeoutError:
                have = len(client.scheduler_info().get("workers", {}))
                raise CampaignError(f"the Dask scheduler at {scheduler} has {have} worker(s), not {workers}, "
                                    f"after {connect_timeout_s:g} s") from None
        n = len(client.scheduler_info().get("workers", {}))
        ex = client.get_executor(pure=False)
        try:
            yield ex, ExecutorInfo(f"Dask scheduler {scheduler} ({n} worker{'s' if n != 1 else ''})", n)
        finally:
            ex.shutdown(wait=False)
    finally:
        client.close()


_SCHEMES = ("tcp", "tls", "ws", "wss")


def _check_address(scheduler: str) -> None:
    """Refuse what is not ``SCHEME://HOST:PORT`` before Dask sees it (its own errors are long)."""
    try:
        u = urlsplit(scheduler)
        port = u.port
    except ValueError:
        port = None
        u = None
    if u is None or u.scheme not in _SCHEMES or not u.hostname or port is None or u.path not in ("", "/"):
        raise CampaignError(f"--scheduler {scheduler!r} is not a Dask scheduler address "
                            f"({'|'.join(_SCHEMES)}://HOST:PORT)")


def _connect(scheduler: str, timeout_s: float) -> Any:  # a distributed.Client, imported here
    _check_address(scheduler)
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover (a dependency of the package)
        raise CampaignError(f"--scheduler needs Dask distributed: {exc}") from None
    try:
        return Client(scheduler, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"cannot reach the Dask scheduler at {scheduler} within {timeout_s:g} s "
                            f"({type(exc).__name__}: {exc})") from None
    except (ValueError, TypeError) as exc:
        raise CampaignError(f"--scheduler {scheduler!r} is not a Dask scheduler address ({exc})") from None
