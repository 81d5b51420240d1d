"""A headless trial: one controller driving one arm for a fixed duration, recorded."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from .controllers import make_controller
from .plant import plant_values
from .sim import ArmSim, Snapshot


@dataclass
class Trial:
    """The record of one run. ``data`` has one row per recorded step, columns as named."""

    controller: str
    values: dict[str, float]
    columns: list[str]
    data: np.ndarray
    diverged: bool
    message: str
    record_every: int
    signals: list[str] = field(default_factory=list)
    # (time s, angle deg) of every step up to the last good one, for the metrics
    response: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))

    def column(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    @property
    def time(self) -> np.ndarray:
        return self.column("time")

    @property
    def angle_deg(self) -> np.ndarray:
        return np.degrees(self.column("angle"))

    @property
    def final_angle_deg(self) -> float:
        return float(self.angle_deg[-1]) if len(self.data) else math.nan

    def write_csv(self, out: TextIO | str | Path) -> None:
        if isinstance(out, (str, Path)):
            with open(out, "w", newline="") as fh:
                return self.write_csv(fh)
        write_table(out, self.columns, self.data)


def write_table(out: TextIO, columns: list[str], rows: np.ndarray) -> None:
    """CSV of a trace: the header, then one row per recorded step (``armlab run --csv``)."""
    w = csv.writer(out)
    w.writerow(columns)
    w.writerows(rows.tolist())


def run_trial(
    values: dict[str, float],
    controller: str,
    duration_s: float,
    model_path: str | Path | None = None,
    record_every: int = 1,
    sim: ArmSim | None = None,
    physics_dt: float | None = None,
) -> Trial:
    """Reset the arm at ``initial_deg`` and run ``controller`` for ``duration_s`` seconds.

    The controller sees ``values``; the plant runs with :func:`plant_values` of them, i.e. it
    also carries ``model_error.payload_kg``, the payload EPC's predictor does not know.
    ``physics_dt`` (s) overrides the model's timestep (a new ``ArmSim`` only); rows stay 1 ms
    apart and the controller runs every 1 ms.
    """
    plant = plant_values(values)
    if sim is None:
        sim = ArmSim(plant, model_path, physics_dt)
    else:
        sim.configure(plant)
    ctrl = make_controller(controller)
    ctrl.reset(values, model_path)
    sim.reset(values["initial_deg"], ctrl.initial_activation())
    steps = int(round(duration_s / sim.dt))
    snap = sim.snapshot()
    signal_names = sorted(ctrl.signals())
    rows = []
    # time and angle of every good step, whatever record_every thins the table to: the
    # metrics must not depend on how the trace is written
    response_t, response_q = [snap.time], [snap.angle]
    recorded = snap.time

    def record(s: Snapshot) -> None:
        sig = ctrl.signals()
        rows.append(s.row() + [sig.get(k, math.nan) for k in signal_names])

    record(snap)
    for i in range(1, steps + 1):
        u = ctrl.compute(snap)
        if not sim.step(u[0], u[1]):
            break
        snap = sim.snapshot()
        response_t.append(snap.time)
        response_q.append(snap.angle)
        if i % record_every == 0:
            record(snap)
            recorded = snap.time
    if snap.time > recorded:  # the last good state, when --every skipped it
        record(snap)
    if sim.diverged:
        failed = sim.snapshot()
        if failed.time > snap.time:  # keep the state that failed (not one MuJoCo reset to t = 0)
            record(failed)
    columns = Snapshot.columns() + [f"ctrl.{k}" for k in signal_names]
    return Trial(
        controller=controller,
        values=dict(values),
        columns=columns,
        data=np.asarray(rows, dtype=float),
        diverged=sim.diverged,
        message=sim.message,
        record_every=record_every,
        signals=signal_names,
        response=np.column_stack([response_t, np.degrees(response_q)]),
    )
