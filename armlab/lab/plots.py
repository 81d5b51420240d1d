"""Streaming uPlot charts of the run: angle, muscle drive, tendon force, fiber length.

Each chart is one viser uPlot whose ``data`` is reassigned from the run record (viser has no
append, so every refresh resends the whole window). x is simulated time. Kept runs
(:mod:`armlab.lab.runs`) are drawn beneath in their own colours, named in the legend,
interpolated onto the current x.

What goes on the wire is kept small, since a classroom's Wi-Fi carries every tab's charts: the
rolling live window is thinned to :data:`LIVE_POINTS` per series (fewer points than the chart
has pixels) on a grid fixed in simulated time, so a point does not wander between refreshes;
a curve goes as float32 (viser would send float64), one of whole numbers (a flag, a signal at
zero) as one or two bytes a point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot as up

MAX_POINTS = 2000  # per series of a whole run (sent once); longer runs are decimated
LIVE_POINTS = 100  # per series of the rolling live window (10 s: a point per 100 ms), resent at every refresh
FLEXOR, EXTENSOR, TARGET = "#d9480f", "#1c7ed6", "#2b2b2b"
PID = "#ae3ec9"  # the gain-scheduled PID: its correction, and a strip while it acts
FLAG_SCALE, FLAG_HEIGHT = "flag", 10.0  # a flag's 1 fills the bottom tenth of its chart


@dataclass(frozen=True)
class Curve:
    label: str
    column: str
    color: str
    scale: float = 1.0  # multiply the recorded value (e.g. rad → deg)
    dash: tuple[float, ...] = ()
    compare: bool = True  # overlay this column from every kept run
    flag: bool = False  # a 0/1 strip along the bottom of the chart: 1 where the column is > 0


DEG = 57.29577951308232
CHARTS: dict[str, tuple[str, tuple[Curve, ...]]] = {
    "angle": ("Elbow angle (deg)", (
        Curve("angle", "angle", "#2f9e44", DEG),
        Curve("target", "lab.target_deg", TARGET, dash=(6, 4), compare=False),
        # the GSC family: a shaded strip while the PID acts (band > 0); NaN gaps would cost uPlot its y axis
        Curve("PID engaged", "ctrl.band", PID, compare=False, flag=True),
    )),
    "drive": ("Excitation u and activation a (-)", (
        Curve("u flexor", "excitation.flexor", FLEXOR, dash=(3, 3), compare=False),
        Curve("a flexor", "activation.flexor", FLEXOR),
        Curve("u extensor", "excitation.extensor", EXTENSOR, dash=(3, 3), compare=False),
        Curve("a extensor", "activation.extensor", EXTENSOR),
        Curve("PID term", "ctrl.pid", PID, compare=False),  # added to the flexor's u (GSC family)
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


def _series(curves: tuple[Curve, ...], runs=()) -> tuple[up.Series, ...]:
    """x, then each kept run's curves (drawn first, so beneath), then the live curves."""
    out = [up.Series(label="t (s)")]
    compared = [c for c in curves if c.compare]
    for r in runs:
        for k, c in enumerate(compared):
            label = r.name if len(compared) == 1 else f"{r.name}: {c.label}"
            out.append(up.Series(label=label, stroke=r.colour, width=1.5, **({"dash": (5, 3)} if k else {})))
    for c in curves:
        label = c.label if not runs else f"live: {c.label}"
        if c.flag:
            out.append(up.Series(label=label, stroke=c.color, fill=c.color + "40", width=1, scale=FLAG_SCALE))
            continue
        out.append(up.Series(label=label, stroke=c.color, width=2, **({"dash": c.dash} if c.dash else {})))
    return tuple(out)


class LivePlots:
    """The four charts; :meth:`show` draws a slice of the run record (and the kept runs).

    The series change only when the kept runs shown change (a keep, rename, hide or removal);
    the charts are then built anew in place. uPlot loses a chart's y axis when a series is
    null throughout, so a kept run with no sample in the shown x range keeps one point.
    """

    def __init__(self, server: viser.ViserServer | viser.ClientHandle, height: int = 170,
                 max_points: int = MAX_POINTS, initial: tuple[list[str], np.ndarray] | None = None,
                 container=None):
        # ``initial``: (columns, rows) of the run so far, drawn from the first frame (no empty axes);
        # ``container``: the GUI container (tab, folder) the charts are in, to rebuild them there
        self.server, self.height, self.container = server, height, container
        self.max_points = max_points  # per series sent; fewer = less to encode per refresh
        self.handles: dict[str, viser.GuiUplotHandle] = {}
        self._runs_shown: tuple = ()  # (key, name, colour) of the kept runs the series carry
        self._block_for: list[str] | None = None  # the record columns _block_plan was made for
        self._block_plan: tuple = ()
        for key, (title, curves) in CHARTS.items():
            first = self._chart_data(curves, initial[0], _thinned(*initial, max_points)) if initial is not None else None
            self.handles[key] = self._add(key, first or tuple(np.zeros(2) for _ in range(1 + len(curves))))

    def _add(self, key: str, data: tuple, runs=(), order: float | None = None) -> viser.GuiUplotHandle:
        title, curves = CHARTS[key]
        return self.server.gui.add_uplot(
            data=data, series=_series(curves, runs), title=title, height=self.height, order=order,
            scales={"x": up.Scale(time=False), FLAG_SCALE: up.Scale(auto=False, range=(0.0, FLAG_HEIGHT))},
            legend=up.Legend(show=True, live=False),
        )

    def _rebuild(self, key: str, data: tuple, runs) -> None:
        """A new chart in the old one's place: viser's client keeps a rebuilt chart's x range
        relative to the old one's, which left it stale (0–16 s around a 5 s trial)."""
        old = self.handles[key]
        if self.container is not None:
            with self.container:
                self.handles[key] = self._add(key, data, runs, order=old.order)
        else:
            self.handles[key] = self._add(key, data, runs, order=old.order)
        old.remove()

    def show(self, columns: list[str], rows: np.ndarray, runs=(), live: bool = False) -> None:
        """Draw ``rows`` (record columns ``columns``) over ``runs`` (the visible
        :class:`~armlab.lab.runs.KeptRun`), thinned to ``max_points`` — to :data:`LIVE_POINTS`
        when ``live`` (the rolling window, redrawn many times a second)."""
        if not len(rows):
            return
        shown = tuple((r.key, r.name, r.colour) for r in runs)
        rows = _thinned(columns, rows, min(self.max_points, LIVE_POINTS) if live else self.max_points)
        if shown == self._runs_shown == ():  # the live run alone, many times a second: one block
            wired = iter(_wire_block(self._live_block(columns, rows)))
            for key, (_, curves) in CHARTS.items():
                _send_wired(self.handles[key], tuple(next(wired) for _ in range(1 + len(curves))))
            return
        charts = {key: self._chart_data(curves, columns, rows, runs) for key, (_, curves) in CHARTS.items()}
        if shown != self._runs_shown:
            for key, data in charts.items():
                self._rebuild(key, data, runs)
        else:  # every chart's series put in wire form together: one numpy pass, not one per series
            wired = iter(wire_arrays([d for data in charts.values() for d in data]))
            for key, data in charts.items():
                _send_wired(self.handles[key], tuple(next(wired) for _ in data))
        self._runs_shown = shown

    def _live_block(self, columns: list[str], rows: np.ndarray) -> np.ndarray:
        """Every chart's series with no kept run (x, then its curves; chart after chart) as one
        (series, rows) float64 block, as :meth:`_chart_data` computes them one by one."""
        if self._block_for != columns:  # which record column, scale and kind each series is
            col = {c: i for i, c in enumerate(columns)}
            series = [(col["time"], 1.0, False) if c is None else (col.get(c.column, -1), c.scale, c.flag)
                      for _, curves in CHARTS.values() for c in (None, *curves)]
            take = np.array([max(i, 0) for i, _, _ in series])
            self._block_plan = (take, np.array([[k] for _, k, _ in series]),
                                np.array([f for _, _, f in series]), np.array([i < 0 for i, _, _ in series]))
            self._block_for = list(columns)
        take, scale, flag, missing = self._block_plan
        m = rows.T[take] * scale  # y · scale, as _live; x and unscaled curves times 1.0: unchanged
        m[flag] = m[flag] > 0
        m[missing] = 0.0
        return m

    def _chart_data(self, curves, columns: list[str], rows: np.ndarray, runs=()) -> tuple | None:
        """One chart's arrays from ``rows`` (already :func:`_thinned`): x, kept runs, live curves."""
        if not len(rows):
            return None
        col = {c: i for i, c in enumerate(columns)}
        x = rows[:, col["time"]]
        live = {c: self._live(c, rows, col, x) for c in curves}
        data = [x] + [self._kept(r, c, x, live[c]) for r in runs for c in curves if c.compare]
        data += [live[c] for c in curves]
        return tuple(np.ascontiguousarray(d, dtype=np.float64) for d in data)

    @staticmethod
    def _live(c: Curve, rows: np.ndarray, col: dict[str, int], x: np.ndarray) -> np.ndarray:
        """A curve's y from the record; zeros for a column this controller does not record."""
        if c.column not in col:
            return np.zeros_like(x)
        y = rows[:, col[c.column]]
        return (y > 0).astype(float) if c.flag else y * c.scale

    def curve(self, chart: str, label: str) -> np.ndarray:
        """The y data a chart shows now for the series labelled ``label`` (for tests, bench)."""
        h = self.handles[chart]
        labels = [s.get("label") for s in h.series]
        if label not in labels and f"live: {label}" in labels:
            label = f"live: {label}"
        return np.asarray(h.data[labels.index(label)])

    @staticmethod
    def _kept(run, c: Curve, x: np.ndarray, live: np.ndarray) -> np.ndarray:
        if c.column in run.columns and len(run.data) >= 2:
            y = np.interp(x, run.column("time"), run.column(c.column) * c.scale, left=np.nan, right=np.nan)
        else:
            y = np.full_like(x, np.nan)
        if not np.isfinite(y).any():
            y[0] = live[0]  # one point, not a line: keeps uPlot's y axis, shows nothing false
        return y


def _thinned(columns: list[str], rows: np.ndarray, points: int) -> np.ndarray:
    """The rows the charts show: :func:`thin` to ``points``; a run of one row (just reset) as
    a point held for 10 ms, so the axes show where the run starts, not an empty 0–100."""
    t = columns.index("time")
    if len(rows) == 1:
        rows = np.repeat(rows, 2, axis=0)
        rows[1, t] += 0.01
    return thin(rows, t, points)


def thin(rows: np.ndarray, time_col: int, points: int) -> np.ndarray:
    """At most about ``points`` rows: every k-th row of the record's fixed time grid (so a kept
    row stays kept as the window scrolls on) and always the newest row (the plot reaches now)."""
    if len(rows) <= points:
        return rows
    stride = -(-len(rows) // points)
    t = rows[:, time_col]
    dt = float(t[1] - t[0])  # the record's row spacing (10 ms); only a trial's last row is off it
    if not dt > 0:
        return np.concatenate([rows[:-1:stride], rows[-1:]])
    keep = np.rint(t * (1.0 / dt)).astype(np.int64) % stride == 0
    keep[-1] = True
    return rows[keep]


def wire_array(y: np.ndarray) -> np.ndarray:
    """One series in the fewest bytes that hold it exactly enough: whole numbers (a 0/1 flag,
    a signal at zero, a whole-degree target) as uint8 or int16, the rest float32 (half of
    float64; 7 digits, far below a pixel). Binary, not a list: viser walks a list in Python
    element by element (measured: more CPU than the bytes saved are worth)."""
    y = np.asarray(y, dtype=float)
    if len(y) and np.isfinite(y).all() and (np.rint(y) == y).all():
        lo, hi = y.min(), y.max()
        if lo >= 0 and hi <= 255:
            return y.astype(np.uint8)
        if lo >= -32768 and hi <= 32767:
            return y.astype(np.int16)
    return y.astype(np.float32)


def wire_arrays(series: list[np.ndarray]) -> list[np.ndarray]:
    """:func:`wire_array` of each series, computed for all at once when they have one length
    (a refresh's charts all share one x): a handful of numpy calls instead of a handful per series."""
    if not series or len({len(y) for y in series}) != 1 or not len(series[0]):
        return [wire_array(y) for y in series]
    return _wire_block(np.stack([np.asarray(y, dtype=float) for y in series]))


def _wire_block(m: np.ndarray) -> list[np.ndarray]:
    """:func:`wire_array` of each row of a (series, points) float64 block (points > 0)."""
    whole = np.isfinite(m).all(axis=1) & (np.rint(m) == m).all(axis=1)
    out = list(m.astype(np.float32))  # each a contiguous row of one block
    if whole.any():
        lo, hi = m.min(axis=1), m.max(axis=1)
        for i in np.flatnonzero(whole).tolist():
            if lo[i] >= 0 and hi[i] <= 255:
                out[i] = m[i].astype(np.uint8)
            elif lo[i] >= -32768 and hi[i] <= 32767:
                out[i] = m[i].astype(np.int16)
    return out


def send_data(handle: viser.GuiUplotHandle, data: tuple) -> None:
    """Assign a chart's data in its wire form (:func:`wire_array`)."""
    _send_wired(handle, tuple(wire_array(d) for d in data))


def _send_wired(handle: viser.GuiUplotHandle, wired: tuple) -> None:
    """Assign a chart's data already in wire form. viser's ``handle.data = ...`` casts every
    array to float64 (twice the bytes, or eight times); its client makes any typed array of the
    dtype sent, which uPlot reads alike, so the props are set and the update queued as viser's
    own setter does, uncast."""
    impl = getattr(handle, "_impl", None)
    if impl is None or not hasattr(handle, "_queue_update"):  # another viser: the public (float64) way
        handle.data = wired
        return
    impl.props.data = wired
    handle._queue_update("data", wired)
