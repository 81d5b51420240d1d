"""A sweep's results CSV: its columns, the points already in it (a cut last line repaired),
and the file read back as numbers and drawn.

One row per trial: the swept values, every metric of :mod:`armlab.metrics`, ``diverged``, and
``error`` (why a trial raised; empty when it ran).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import params as P
from .metrics import KEYS

if TYPE_CHECKING:
    from .sweep import Axis

METRIC_COLUMNS = list(KEYS) + ["diverged"]
RESULT_COLUMNS = METRIC_COLUMNS + ["error"]  # error: why a trial failed, empty when it ran


def point_key(point) -> tuple[str, ...]:
    return tuple(repr(float(x)) for x in point)


def points_done(out: Path, header: list[str], names: list[str]) -> tuple[set, int]:
    """Keys of the points already in ``out`` and how many cut rows were dropped from it.

    A last line without its newline (a kill -9, a full disk) is cut off the file, so that its
    point runs again and the next row starts on a line of its own; so is a row of the wrong width.
    """
    data = out.read_bytes()
    dropped = 0
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
        dropped += 1
    rows = list(csv.reader(data.decode().splitlines()))
    if rows and rows[0] != header:
        raise P.ParamError(f"--resume: {out} has columns {rows[0][:len(names)]}..., this sweep "
                           f"{names + ['...']} (a sweep of another armlab version or grid); start a new --out")
    good = [r for r in rows[1:] if len(r) == len(header)]
    dropped += sum(1 for r in rows[1:] if r and len(r) != len(header))
    if dropped:
        with open(out, "w", newline="") as fh:
            csv.writer(fh).writerows([header] + good)
    return {point_key(float(x) for x in r[: len(names)]) for r in good}, dropped


def rows_in(out: Path) -> int:
    """Data rows in a sweep CSV (0 when there is none)."""
    try:
        with open(out, newline="") as fh:
            return max(0, sum(1 for _ in csv.reader(fh)) - 1)
    except OSError:
        return 0


def read_results(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and a float array (None → nan, True/False → 1/0) of a sweep CSV's numeric columns
    (the swept values and the metrics; not the error text)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header = [c for c in rows[0] if c != "error"]
    words = {"": math.nan, "None": math.nan, "True": 1.0, "False": 0.0}

    def num(x: str) -> float:
        return words[x] if x in words else float(x)

    data = [[num(x) for x in r[: len(header)]] for r in rows[1:]]
    return header, np.array(data, dtype=float).reshape(-1, len(header))


def draw_results(axes: list[Axis], header: list[str], data: np.ndarray, metric: str):
    """A matplotlib Figure: heat map of ``metric`` over two parameters, a curve over one."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if metric not in header:
        raise P.ParamError(f"--plot: unknown metric '{metric}'; choose from {', '.join(METRIC_COLUMNS)}")
    col = header.index(metric)
    fig = Figure(figsize=(6.4, 4.8), dpi=110)
    FigureCanvasAgg(fig)  # no pyplot: safe from the lab's threads
    ax = fig.add_subplot()
    if len(axes) == 1:
        order = np.argsort(data[:, 0])
        ax.plot(data[order, 0], data[order, col], "o-")
        ax.set_xlabel(axes[0].name)
        ax.set_ylabel(metric)
    else:
        xs, ys = np.array(axes[0].values), np.array(axes[1].values)
        grid = np.full((len(ys), len(xs)), np.nan)
        for row in data:
            i = int(np.argmin(np.abs(ys - row[1])))
            j = int(np.argmin(np.abs(xs - row[0])))
            grid[i, j] = row[col]
        mesh = ax.pcolormesh(xs, ys, np.ma.masked_invalid(grid), shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=f"{metric} (blank: none)")
        ax.set_xlabel(axes[0].name)
        ax.set_ylabel(axes[1].name)
    ax.set_title(f"{metric} over the sweep")
    fig.tight_layout()
    return fig


def plot_results(path: Path, axes: list[Axis], metric: str, png: Path) -> Path:
    """Heat map (or curve) of ``metric`` from a sweep CSV, saved as PNG."""
    header, data = read_results(path)
    draw_results(axes, header, data, metric).savefig(png)
    return png
