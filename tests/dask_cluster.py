"""A real Dask scheduler and workers on 127.0.0.1, each its own process, for the sweep's failure
tests: started by the test, killed by it, every wait bounded."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from waiting import until

ROOT = Path(__file__).resolve().parents[1]


class DaskCluster:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []
        self.workers: list[subprocess.Popen] = []
        info = tmp / "scheduler.json"
        self.scheduler = self._start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                      "--scheduler-file", str(info)])
        assert until(lambda: info.exists() and info.read_text().strip(), timeout=60), "no scheduler"
        self.address = until(lambda: json.loads(info.read_text()).get("address"), timeout=10)

    def _start(self, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"dask-{len(self.procs)}.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "dask", *args], cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        self.procs.append(proc)
        return proc

    def add_worker(self, nthreads: int = 1) -> subprocess.Popen:
        """A worker without a nanny (killing it loses it for good), gone 10 s after its scheduler."""
        w = self._start(["worker", self.address, "--nthreads", str(nthreads), "--no-nanny", "--no-dashboard",
                         "--host", "127.0.0.1", "--death-timeout", "10", "--memory-limit", "0"])
        self.workers.append(w)
        return w

    def wait_for_workers(self, n: int, timeout: float = 90.0) -> None:
        from distributed import Client

        with Client(self.address, timeout=30, set_as_default=False) as c:
            c.wait_for_workers(n, timeout=timeout)

    @staticmethod
    def kill(proc: subprocess.Popen) -> None:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)

    def close(self) -> None:
        for p in reversed(self.procs):
            self.kill(p)


def wait_for_rows(csv_path: Path, n: int, timeout: float = 90.0) -> bool:
    """Whether ``csv_path`` has at least ``n`` data rows within ``timeout`` seconds."""
    def rows():
        try:
            return max(0, len(csv_path.read_text().splitlines()) - 1) >= n
        except OSError:
            return False
    return bool(until(rows, timeout=timeout, every=0.1))


def run_armlab(args: list[str], timeout: float) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "armlab.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)
    return done, time.monotonic() - t0
