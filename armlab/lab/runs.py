"""Kept runs: up to six finished or frozen runs, named and coloured, to compare with the live one.

No viser here. A :class:`KeptRun` is an immutable copy of a run record with what produced it
(controller, every parameter, the metrics when it was kept); :class:`RunShelf` holds them for one
session, safe to use from GUI callbacks and the pump at once. Its ``version`` changes whenever
what the plots or tables show must change.
"""

from __future__ import annotations

import io
import math
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from .. import params as P
from ..controllers import parameter_matters as relevant
from ..trial import write_table

MAX_KEPT = 6
# one colour per slot, told apart from the live curves (green angle, orange/blue muscles, black target)
COLOURS = ("#7048e8", "#e64980", "#1098ad", "#f59f00", "#5c940d", "#862e9c")
NAME_DIFFS = 3  # parameters named in a run's name; more become "+N"


def differences(values: dict[str, float], controller: str) -> list[tuple[str, float]]:
    """(name, value) of every parameter ``controller`` uses whose value is not the default."""
    return [(p.name, values[p.name]) for p in P.PARAMS
            if p.name in values and values[p.name] != p.default and relevant(p.name, controller)]


def nearest_preset(values: dict[str, float], controller: str) -> tuple[str | None, list[tuple[str, float]]]:
    """(the preset the setting starts from, or None; the differences it does not explain).
    A preset counts when every value of it the controller uses is in ``values``; the one that
    explains most differences wins."""
    from ..presets import PRESETS

    diffs = differences(values, controller)
    best, left = None, diffs
    for name, preset in PRESETS.items():
        used = {k: v for k, v in preset.values.items() if relevant(k, controller)}
        if not used or any(values.get(k) != v for k, v in used.items()):
            continue
        rest = [(n, v) for n, v in diffs if n not in used]
        if len(rest) < len(left):
            best, left = name, rest
    return best, left


def run_name(values: dict[str, float], controller: str) -> str:
    """'epc · fig11, friction_loss=0': the controller, the preset it starts from and what else
    differs from the defaults (the first few)."""
    preset, diffs = nearest_preset(values, controller)
    parts = ([preset] if preset else []) + [f"{n}={v:g}" for n, v in diffs[:NAME_DIFFS]]
    if not parts:
        return f"{controller} · defaults"
    more = f" +{len(diffs) - NAME_DIFFS}" if len(diffs) > NAME_DIFFS else ""
    return f"{controller} · {', '.join(parts)}{more}"


@dataclass(frozen=True)
class KeptRun:
    """One kept run: ``data`` rows under ``columns`` (the lab's record, incl. lab.* columns)."""

    key: int  # unique within the shelf, stable while the run is kept
    name: str
    colour: str
    controller: str
    values: dict[str, float]
    columns: tuple[str, ...]
    data: np.ndarray
    metrics: dict | None
    push: dict | None
    kept_at: float  # Unix time
    visible: bool = True

    def column(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    def file_name(self) -> str:
        return csv_name(self.controller, self.kept_at)

    def csv(self) -> str:
        return table_csv(list(self.columns), self.data, self.controller, self.values,
                         self.metrics, self.push, self.name)


def csv_name(controller: str, when: float) -> str:
    """'armlab-epc-20261214-211503.csv': which controller, and when."""
    return f"armlab-{controller}-{time.strftime('%Y%m%d-%H%M%S', time.localtime(when))}.csv"


def table_csv(columns: list[str], data: np.ndarray, controller: str, values: dict[str, float],
              metrics: dict | None, push: dict | None, name: str = "") -> str:
    """A run as CSV that says what it is: commented lines with the run's name, controller,
    every parameter and its metrics, then the table as ``armlab run --csv`` writes it (the lab's
    own ``lab.*`` columns left out)."""
    keep = [i for i, c in enumerate(columns) if not c.startswith("lab.")]
    comments = [f"armlab run: {name or run_name(values, controller)}", f"controller: {controller}"]
    comments += [f"param {p.name} = {values[p.name]:g} {p.unit}".rstrip(" -") for p in P.PARAMS if p.name in values]
    for title, m in (("metric", metrics), ("push", push)):
        for k, v in (m or {}).items():
            shown = "none" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:g}" \
                if isinstance(v, (int, float)) else str(v)
            comments.append(f"{title} {k} = {shown}")
    out = io.StringIO()
    write_table(out, [columns[i] for i in keep], data[:, keep], comments=comments)
    return out.getvalue()


class RunShelf:
    """Up to :data:`MAX_KEPT` kept runs of one session, in the order kept."""

    def __init__(self):
        self._lock = threading.Lock()
        self._runs: list[KeptRun] = []
        self._next_key = 0
        self.version = 0

    def runs(self) -> list[KeptRun]:
        with self._lock:
            return list(self._runs)

    def keep(self, columns: list[str], data: np.ndarray, controller: str, values: dict[str, float],
             metrics: dict | None = None, push: dict | None = None, name: str | None = None) -> KeptRun:
        """Keep a copy of a run; raises ParamError when the shelf is full or the run is empty."""
        if len(data) < 2:
            raise P.ParamError("nothing to keep yet: the run has no data (press Play or Run trial)")
        with self._lock:
            if len(self._runs) >= MAX_KEPT:
                raise P.ParamError(f"{MAX_KEPT} runs are kept already: remove one first")
            used = {r.colour for r in self._runs}
            colour = next(c for c in COLOURS if c not in used)
            run = KeptRun(self._next_key, name or run_name(values, controller), colour, controller,
                          dict(values), tuple(columns), np.array(data, dtype=float), metrics, push, time.time())
            self._next_key += 1
            self._runs.append(run)
            self.version += 1
            return run

    def _change(self, key: int, **changes) -> None:
        with self._lock:
            for i, r in enumerate(self._runs):
                if r.key == key:
                    self._runs[i] = replace(r, **changes)
                    self.version += 1
                    return

    def rename(self, key: int, name: str) -> None:
        name = " ".join(str(name).split())[:80]
        if name:
            self._change(key, name=name)

    def show(self, key: int, visible: bool) -> None:
        self._change(key, visible=bool(visible))

    def remove(self, key: int) -> None:
        with self._lock:
            before = len(self._runs)
            self._runs = [r for r in self._runs if r.key != key]
            if len(self._runs) != before:
                self.version += 1

