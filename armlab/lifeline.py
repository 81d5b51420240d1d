"""Worker processes that end on their own soon after the process that started them dies.

A sweep (or a tune) whose ``armlab`` is killed with SIGKILL — a closed terminal, the OOM killer,
a CI timeout — never gets to shut its pool down; without this its workers would keep the cores
busy until killed by hand. Use it as a pool's initializer:

    ProcessPoolExecutor(..., initializer=die_with_parent, initargs=(os.getpid(),))

or take :func:`process_pool`, which does exactly that with the spawn start method.

Two mechanisms, because each has a gap: on Linux the kernel sends SIGKILL at once when the
parent goes (``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread polls ``os.getppid()``
and exits when the worker has been re-parented. The thread also covers a parent that died
before the worker got to call prctl.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

PR_SET_PDEATHSIG, PR_SET_NAME = 1, 15  # <linux/prctl.h>
POLL_S = 0.5
THREAD_NAME = b"armlab-lifeline"  # the watchdog's name in /proc/PID/task/*/comm (at most 15 bytes)


def _prctl(option: int, arg) -> bool:
    """Linux's prctl(2) through libc; whether it took (False elsewhere)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(option, arg, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent_pid: int, poll_s: float) -> None:
    _prctl(PR_SET_NAME, THREAD_NAME)  # visible from outside: top -H, and the tests' readiness check
    while True:
        time.sleep(poll_s)
        if os.getppid() != parent_pid:
            os._exit(1)  # nobody is left to take our results; flush nothing, run no atexit


def die_with_parent(parent_pid: int, poll_s: float = POLL_S) -> None:
    """Make this process exit soon after ``parent_pid`` (its parent) dies. Call it in the child,
    e.g. as a pool initializer with ``initargs=(os.getpid(),)`` taken in the parent.

    Note PR_SET_PDEATHSIG fires when the parent *thread* that started the child exits; so create
    and use a pool in one thread (as ``run_sweep`` does), not in a thread that ends before it.
    """
    _prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))  # the kernel's word: at once, even mid-C-call
    if os.getppid() != parent_pid:  # it died before we asked
        os._exit(1)
    threading.Thread(target=_watch, args=(parent_pid, poll_s), name=THREAD_NAME.decode(), daemon=True).start()


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A process pool of ``workers`` whose workers die with this process."""
    # spawn, not fork: the lab calls this from a process that runs threads
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=die_with_parent, initargs=(os.getpid(),))


def terminate_workers(pool: ProcessPoolExecutor) -> None:
    """Kill a local pool's workers now (a cancelled sweep must not wait for a running chunk).

    ``ProcessPoolExecutor.terminate_workers`` is Python 3.14's; before it, the pool's process
    table (a private attribute, hence the getattr) is the only handle on them.
    """
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            proc.terminate()
        except (OSError, ValueError, AttributeError):  # already gone
            pass
