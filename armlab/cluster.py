"""A Dask cluster behind a sweep or a tune: connect within a bounded time, and watch it while
chunks run (:func:`dask_executor` does both, for either command).

Nothing here waits forever: a wrong address fails at once, a port where no scheduler answers
fails after ``connect_timeout_s``, and a running sweep gives up (:class:`ClusterLost`) when the
scheduler has been unreachable for ``connect_timeout_s`` or no worker has been connected for
``worker_timeout_s``. Dask reruns the tasks of a worker that dies by itself; the watch counts
those workers and the chunks they were running, so the summary can say so.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

from . import params as P

SCHEMES = ("tcp", "tls", "ws", "wss")
CONNECT_TIMEOUT_S = 8.0
WORKER_TIMEOUT_S = 60.0
WATCH_EVERY_S = 1.0


class ClusterLost(RuntimeError):
    """The cluster went away mid-sweep (scheduler unreachable, or no worker left)."""


def check_address(address: str) -> str:
    """'tcp://HOST:PORT' (a bare 'HOST:PORT' means tcp) with a known protocol and a host that
    resolves; raises ParamError with one line otherwise."""
    scheme, sep, rest = address.strip().partition("://")
    if not sep:
        scheme, rest = "tcp", address.strip()
    if scheme not in SCHEMES:
        raise P.ParamError(f"--dask {address}: unknown protocol '{scheme}://'; use "
                           f"{' or '.join(s + '://' for s in SCHEMES)}HOST:PORT, e.g. tcp://127.0.0.1:8786")
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise P.ParamError(f"--dask {address}: expected {scheme}://HOST:PORT, e.g. tcp://127.0.0.1:8786")
    try:
        socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError):
        raise P.ParamError(f"--dask {address}: unknown host '{host}'") from None
    return f"{scheme}://{rest}"


def _quiet_dask_logs() -> None:
    """Dask logs its reconnects and failures at ERROR on stderr; the sweep says in one line what
    went wrong and what to do, so only Dask's critical messages stay. Its client's event loop is
    tornado's, which logs a scheduler's death as tracebacks of closed streams ("Exception in
    callback … StreamClosedError", seen once in CI in 3 runs of the scheduler-death test): those
    go too. Nothing else in these commands runs on tornado."""
    for name in ["distributed", "tornado", *logging.root.manager.loggerDict]:
        if name in ("distributed", "tornado") or name.startswith(("distributed.", "tornado.")):
            logging.getLogger(name).setLevel(logging.CRITICAL)


def connect(address: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` on ``address``, or ParamError (one line) within ``timeout_s``.

    The attempt runs in a thread with a deadline of its own: a port where something other than
    a scheduler listens keeps Dask's handshake waiting far past its ``timeout``.
    """
    from distributed import Client  # optional extra: armlab[cluster]

    target = check_address(address)
    host, port = target.partition("://")[2].rsplit(":", 1)
    try:  # nothing listening is known at once; Dask would retry until its timeout
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except ConnectionRefusedError:
        raise P.ParamError(f"--dask {address}: nothing listens there (connection refused); "
                           "is `dask scheduler` running?") from None
    except OSError:
        pass  # a slow or filtered network: let Dask try within the timeout
    _quiet_dask_logs()
    box: dict = {}

    def attempt() -> None:
        try:
            box["client"] = Client(target, timeout=timeout_s, set_as_default=False)
        except Exception as exc:  # any failure to connect is the same one line to the user
            box["error"] = exc

    thread = threading.Thread(target=attempt, name="armlab-dask-connect", daemon=True)
    thread.start()
    thread.join(timeout_s + 1.0)
    if "client" in box:
        return box["client"]
    why = f" ({type(box['error']).__name__})" if "error" in box else ""
    raise P.ParamError(f"--dask {address}: no Dask scheduler answered there within {timeout_s:g} s{why}; "
                       "is `dask scheduler` running? (--connect-timeout sets the wait)")


class ClusterWatch:
    """Looks at the cluster between chunks: raises ClusterLost, counts lost workers and the
    chunks they were running (which Dask then runs again elsewhere)."""

    def __init__(self, client, address: str, connect_timeout_s: float = CONNECT_TIMEOUT_S,
                 worker_timeout_s: float = WORKER_TIMEOUT_S):
        self.client, self.address = client, address
        self.connect_timeout_s, self.worker_timeout_s = connect_timeout_s, worker_timeout_s
        self.seen: set[str] = set()
        self.lost: set[str] = set()
        self.rerun = 0
        self._busy: dict[str, int] = {}
        self._down_since: float | None = None
        self._empty_since: float | None = None
        self._next = 0.0

    def threads(self) -> int:
        """Worker threads connected now, waiting up to worker_timeout_s for the first worker."""
        try:
            self.client.wait_for_workers(1, timeout=self.worker_timeout_s)
        except (TimeoutError, OSError):
            raise ClusterLost(f"no Dask worker connected to {self.address} within "
                              f"{self.worker_timeout_s:g} s (--worker-timeout)") from None
        nthreads = self.client.nthreads()
        self.seen |= set(nthreads)
        return max(1, sum(nthreads.values()))

    def scheduler_up(self) -> bool:
        return self.client.status == "running"

    def check(self, force: bool = False) -> None:
        """At most every WATCH_EVERY_S (unless ``force``): raise ClusterLost when it is gone."""
        now = time.monotonic()
        if not force and now < self._next:
            return
        self._next = now + WATCH_EVERY_S
        processing = None
        if self.scheduler_up():
            try:
                processing = self.client.processing()
            except (OSError, TimeoutError):
                processing = None
        if processing is None:
            self._down_since = self._down_since or now
            if now - self._down_since >= self.connect_timeout_s:
                raise ClusterLost(f"the Dask scheduler at {self.address} went away "
                                  f"(unreachable for {self.connect_timeout_s:g} s)")
            return
        self._down_since = None
        workers = set(processing)
        for gone in self.seen - workers - self.lost:
            self.lost.add(gone)
            self.rerun += self._busy.get(gone, 0)
        self.seen |= workers
        self._busy = {w: len(keys) for w, keys in processing.items()}
        if workers:
            self._empty_since = None
            return
        self._empty_since = self._empty_since or now
        if now - self._empty_since >= self.worker_timeout_s:
            raise ClusterLost(f"no Dask worker left on {self.address} for {self.worker_timeout_s:g} s "
                              "(--worker-timeout)")


@dataclass(frozen=True)
class DaskRun:
    """What :func:`dask_executor` yields: an Executor on the cluster, its watch, and the worker
    threads connected when it started (chunks are sized by these, not by this machine)."""

    executor: object  # distributed's ClientExecutor: a concurrent.futures.Executor
    watch: ClusterWatch
    threads: int


@contextmanager
def dask_executor(address: str, connect_timeout_s: float = CONNECT_TIMEOUT_S,
                  worker_timeout_s: float = WORKER_TIMEOUT_S) -> Iterator[DaskRun]:
    """Connect (ParamError in one line), wait for a worker (ClusterLost), yield a
    :class:`DaskRun`; the client closes on the way out, within 5 s even if the scheduler is gone.
    Callers call ``watch.check()`` while they wait for chunks, so that a lost cluster ends them."""
    client = connect(address, connect_timeout_s)
    try:
        watch = ClusterWatch(client, address, connect_timeout_s, worker_timeout_s)
        threads = watch.threads()
        yield DaskRun(client.get_executor(pure=False), watch, threads)
    finally:
        client.close(timeout=5)
