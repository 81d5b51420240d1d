"""Streaming uPlot charts of the run: angle, muscle drive, tendon force, fiber length.

Each chart is one viser uPlot whose ``data`` is reassigned from the run record (viser has no
append; reassigning a 2000-point window costs well under a millisecond). x is simulated time.
A kept baseline run is drawn dashed grey beneath, interpolated onto the current x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot as up

MAX_POINTS = 2000  # per series; longer windows are decimated
FLEXOR, EXTENSOR, TARGET, BASELINE = "#d9480f", "#1c7ed6", "#2b2b2b", "#9e9e9e"


@dataclass(frozen=True)
class Curve:
    label: str
    column: str
    color: str
    scale: float = 1.0  # multiply the recorded value (e.g. rad → deg)
    dash: tuple[float, ...] = ()
    baseline: bool = True  # overlay this column from the kept baseline


DEG = 57.29577951308232
CHARTS: dict[str, tuple[str, tuple[Curve, ...]]] = {
    "angle": ("Elbow angle (deg)", (
        Curve("angle", "angle", "#2f9e44", DEG),
        Curve("target", "lab.target_deg", TARGET, dash=(6, 4), baseline=False),
    )),
    "drive": ("Excitation u and activation a (-)", (
        Curve("u flexor", "excitation.flexor", FLEXOR, dash=(3, 3), baseline=False),
        Curve("a flexor", "activation.flexor", FLEXOR),
        Curve("u extensor", "excitation.extensor", EXTENSOR, dash=(3, 3), baseline=False),
        Curve("a extensor", "activation.extensor", EXTENSOR),
    )),
    "force": ("Tendon force (N)", (
        Curve("flexor", "tendon_force.flexor", FLEXOR),
        Curve("extensor", "tendon_force.extensor", EXTENSOR),
    )),
    "fiber": ("Normalized fiber length (L/L0)", (
        Curve("flexor", "fiber_length_norm.flexor", FLEXOR),
        Curve("extensor", "fiber_length_norm.extensor", EXTENSOR),
    )),
}


def _series(curves: tuple[Curve, ...]) -> tuple[up.Series, ...]:
    """x, then the baseline curves (drawn first, so beneath), then the live curves."""
    out = [up.Series(label="t (s)")]
    for c in curves:
        if c.baseline:
            out.append(up.Series(label=f"baseline {c.label}", stroke=BASELINE, width=1.5,
                                 dash=(4, 4)))
    for c in curves:
        out.append(up.Series(label=c.label, stroke=c.color, width=2, **({"dash": c.dash} if c.dash else {})))
    return tuple(out)


class LivePlots:
    """The four charts; :meth:`show` draws a slice of the run record (and the baseline).

    The series never change after creation: viser rebuilds a chart whose series change and
    then keeps a stale x range. uPlot loses a chart's y axis when a series is null throughout,
    so a missing baseline is a copy of the live curve, hidden beneath it, rather than NaN.
    """

    def __init__(self, server: viser.ViserServer | viser.ClientHandle, height: int = 170,
                 max_points: int = MAX_POINTS, initial: tuple[list[str], np.ndarray] | None = None):
        # ``initial``: (columns, rows) of the run so far, drawn from the first frame (no empty axes)
        self.max_points = max_points  # per series sent; fewer = less to encode per refresh
        self.handles: dict[str, viser.GuiUplotHandle] = {}
        for key, (title, curves) in CHARTS.items():
            n = 1 + len(curves) + sum(c.baseline for c in curves)
            first = self._chart_data(curves, *initial) if initial is not None else None
            self.handles[key] = server.gui.add_uplot(
                data=first or tuple(np.zeros(2) for _ in range(n)), series=_series(curves), title=title, height=height,
                scales={"x": up.Scale(time=False)}, legend=up.Legend(show=True, live=False),
            )

    def show(self, columns: list[str], rows: np.ndarray, baseline: dict[str, np.ndarray] | None) -> None:
        """Draw ``rows`` (record columns ``columns``), thinned to ``max_points``."""
        if not len(rows):
            return
        for key, (_, curves) in CHARTS.items():
            self.handles[key].data = self._chart_data(curves, columns, rows, baseline)

    def _chart_data(self, curves, columns: list[str], rows: np.ndarray, baseline=None) -> tuple | None:
        """One chart's arrays: x, baselines, live curves. A run of one row (just reset) is drawn
        as a point held for 10 ms, so the axes show where the run starts, not an empty 0–100."""
        if not len(rows):
            return None
        col = {c: i for i, c in enumerate(columns)}
        if len(rows) == 1:
            rows = np.repeat(rows, 2, axis=0)
            rows[1, col["time"]] += 0.01
        stride = max(1, -(-len(rows) // self.max_points))
        rows = rows[::stride]
        x = rows[:, col["time"]]
        live = {c: rows[:, col[c.column]] * c.scale if c.column in col else np.zeros_like(x) for c in curves}
        data = [x] + [self._baseline(baseline, c, x, live[c]) for c in curves if c.baseline]
        data += [live[c] for c in curves]
        return tuple(np.ascontiguousarray(d, dtype=np.float64) for d in data)

    def curve(self, chart: str, label: str) -> np.ndarray:
        """The y data a chart shows now for the series labelled ``label`` (for tests, bench)."""
        h = self.handles[chart]
        labels = [s.get("label") for s in h.series]
        return np.asarray(h.data[labels.index(label)])

    @staticmethod
    def _baseline(baseline, c: Curve, x: np.ndarray, live: np.ndarray) -> np.ndarray:
        if baseline and c.column in baseline and len(baseline["time"]) >= 2:
            y = np.interp(x, baseline["time"], baseline[c.column] * c.scale, left=np.nan, right=np.nan)
            if np.isfinite(y).any():
                return y
        return live
