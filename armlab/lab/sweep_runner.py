"""A small sweep run in the background of the lab, without viser.

The trials run in a worker *process* (``armlab.sweep.run_sweep`` with one local worker), so the
live arm's thread keeps the interpreter to itself and stays at real time. Rows arrive as chunks
finish; ``ranked`` offers the best row first for the metric the user chose.
"""

from __future__ import annotations

import math
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

from .. import params as P
from ..sweep import METRIC_COLUMNS, Axis, SweepCancelled, run_sweep

MAX_TRIALS = 200


@dataclass
class SweepState:
    """What the UI may show: progress, the rows so far, and how it ended."""

    axes: list[Axis] = field(default_factory=list)
    total: int = 0
    rows: list[list] = field(default_factory=list)
    running: bool = False
    error: str = ""
    wall_s: float = 0.0

    @property
    def done(self) -> int:
        return len(self.rows)


def _sort_key(metric: str, row: list, n_axes: int):
    """Lower is better for every metric; an error is compared by its magnitude."""
    value = row[n_axes + METRIC_COLUMNS.index(metric)]
    diverged = row[n_axes + METRIC_COLUMNS.index("diverged")]
    if value is None or diverged is True or (isinstance(value, float) and not math.isfinite(value)):
        return (1, 0.0)  # rows without the metric go last
    return (0, abs(value) if metric == "steady_state_error_deg" else float(value))


MAX_CONCURRENT = 2  # sweeps at once in one server: sandbox mode has a panel per tab
BACKGROUND_SLOTS = threading.BoundedSemaphore(MAX_CONCURRENT)


class BackgroundSweep:
    """Run one sweep at a time in a thread that waits on a worker process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = SweepState()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self._dir = tempfile.TemporaryDirectory(prefix="armlab-sweep-")

    def start(self, controller: str, axes: list[Axis], base: dict[str, float], duration_s: float) -> None:
        """Validate and start; raises ParamError with a one-line message when it cannot."""
        total = math.prod(len(a.values) for a in axes)
        if not axes or total < 1:
            raise P.ParamError("choose at least one parameter to sweep")
        if total > MAX_TRIALS:
            raise P.ParamError(f"{total} trials is more than the lab runs ({MAX_TRIALS}); use `armlab sweep`")
        if not (0.1 <= duration_s <= 30.0):
            raise P.ParamError(f"trial duration {duration_s} s is outside [0.1, 30] s")
        with self._lock:
            if self._state.running:
                raise P.ParamError("a sweep is already running")
            if not BACKGROUND_SLOTS.acquire(blocking=False):
                raise P.ParamError(f"{MAX_CONCURRENT} sweeps are already running on this server "
                                   "(each takes a CPU core from the live arms); try again shortly")
            self._state = SweepState(axes=list(axes), total=total, running=True)
        self._cancel.clear()
        out = Path(self._dir.name) / "lab-sweep.csv"
        self._thread = threading.Thread(
            target=self._run, args=(controller, axes, dict(base), duration_s, out),
            name="armlab-sweep", daemon=True)
        self._thread.start()

    def _run(self, controller, axes, base, duration_s, out) -> None:
        def on_rows(rows):
            with self._lock:
                self._state.rows.extend(rows)

        error = ""
        wall = 0.0
        try:
            summary = run_sweep(controller, axes, base, duration_s, out, workers=1, progress=False, force=True,
                                chunk=max(1, self._state.total // 20), on_rows=on_rows,
                                cancel=self._cancel)
            wall = summary["wall_s"]
        except SweepCancelled:
            error = "cancelled"
        except Exception as exc:  # the lab must stay up; the user sees why
            error = f"sweep failed: {exc}"
        with self._lock:
            self._state.running = False
            self._state.error = error
            self._state.wall_s = wall
        BACKGROUND_SLOTS.release()

    def cancel(self) -> None:
        self._cancel.set()

    def state(self) -> SweepState:
        with self._lock:
            s = self._state
            return SweepState(axes=list(s.axes), total=s.total, rows=list(s.rows), running=s.running,
                              error=s.error, wall_s=s.wall_s)

    def ranked(self, metric: str, state: SweepState | None = None) -> list[list]:
        """The rows so far (or of ``state``, a copy already taken), best first by ``metric``."""
        if metric not in METRIC_COLUMNS or metric == "diverged":
            raise P.ParamError(f"unknown metric '{metric}'")
        s = state if state is not None else self.state()
        return sorted(s.rows, key=lambda r: _sort_key(metric, r, len(s.axes)))

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def close(self) -> None:
        self.cancel()
        self.join(10.0)
        self._dir.cleanup()
