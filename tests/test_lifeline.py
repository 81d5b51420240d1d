"""Nothing left running: a sweep's or the lab's worker processes end soon after their parent,
however it stops (armlab.lifeline; issue 15)."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from processes import alive, descendants, still_alive_after
from waiting import until

ROOT = Path(__file__).resolve().parents[1]
GONE_WITHIN_S = 5.0

# The lab as `armlab serve` runs it, with a long background sweep started (as the Sweep tab does).
LAB_WITH_SWEEP = """
from armlab import params as P
from armlab.lab.app import LabApp
from armlab.lab.cli import serve_until_stopped
from armlab.sweep import Axis
app = LabApp(port=0, controller="epc").start()
app.sweep.runner.start("epc", [Axis("target_deg", tuple(float(x) for x in range(10, 110)))], P.defaults(), 30.0)
print("serving", flush=True)
serve_until_stopped(app)
"""


def _workers(pid: int) -> set[int]:
    """Spawned multiprocessing workers below ``pid`` that are running (their initializer done:
    the lifeline's watchdog thread is up). A worker killed still importing exits once there."""
    found = set()
    for p in descendants(pid):
        try:
            running = any(Path(t, "comm").read_text().strip() == "armlab-lifeline"
                          for t in Path(f"/proc/{p}/task").iterdir())
        except OSError:
            continue
        if running:
            found.add(p)
    return found


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen, left: set[int]) -> None:
    """End the test's processes, orphans included (a failed test must not leave them running)."""
    for p in left | descendants(proc.pid):
        if alive(p):
            os.kill(p, signal.SIGKILL)
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=30)


def test_sweep_workers_exit_when_the_sweep_is_killed(tmp_path):
    proc = _start(["-m", "armlab.cli", "sweep", "--controller", "epc", "--grid", "target_deg=10:120:400",
                   "--duration", "30", "--out", str(tmp_path / "big.csv"), "--workers", "2"])
    left: set[int] = set()
    try:
        assert until(lambda: len(_workers(proc.pid)) >= 2, timeout=60), "the sweep started no workers"
        left = descendants(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        assert still_alive_after(left, GONE_WITHIN_S) == set()
    finally:
        _stop(proc, left)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT, signal.SIGHUP],
                         ids=lambda s: s.name)
def test_the_lab_leaves_no_process_behind_however_it_stops(sig):
    proc = _start(["-c", LAB_WITH_SWEEP])
    left: set[int] = set()
    try:
        assert proc.stdout.readline().strip() == "serving", proc.stderr.read()
        assert until(lambda: _workers(proc.pid), timeout=60), "the lab's sweep started no worker"
        left = descendants(proc.pid)
        proc.send_signal(sig)
        proc.wait(30)  # a stop by SIGTERM, Ctrl-C or a closed terminal is prompt, not a hang
        if sig != signal.SIGKILL:
            assert proc.returncode == 0, proc.stderr.read()
        assert still_alive_after(left, GONE_WITHIN_S) == set()
    finally:
        _stop(proc, left)
