"""A run against its own fine-step limit: the same trial with a 20× smaller physics step.

The controllers keep their 1 kHz period in both runs (``ArmSim.substeps``), so the two differ
only in how finely the physics is integrated. ``armlab converge`` prints the comparison for
presets × controllers; the reproduction report and the tests use :func:`compare_to_fine_step`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import params as P
from .batch_control import run_batch
from .controllers import CONTROLLERS
from .plant import load_model
from .progress import add_progress_flag, progress_bar
from .sim import CONTROL_PERIOD_S, physics_substeps

if TYPE_CHECKING:
    from .trial import Trial

FINE_FACTOR = 20  # the fine-step run's physics step is the model's over this
# What "agrees with its fine-step limit" means (issue 10)
MAX_ANGLE_DIFF_DEG = 0.5
MAX_OVERSHOOT_DIFF_PP = 2.0
MAX_TIME_DIFF_FRACTION = 0.03
COMPARED_TIMES = ("rise_time_s", "settling_time_s")
COMPARED = ("overshoot_pct", *COMPARED_TIMES, "oscillations", "steady_state_error_deg")


@dataclass(frozen=True)
class Convergence:
    """One run at the model's step against the same run at a FINE_FACTOR× smaller one."""

    label: str
    controller: str
    physics_dt_ms: float
    fine_dt_ms: float
    max_angle_diff_deg: float  # largest |angle − fine angle| over the run, at every 1 ms row
    at_time_s: float  # where it occurs
    metrics: dict  # step_info at the model's step (None where undefined)
    fine_metrics: dict
    diverged: tuple[bool, bool]

    def failures(self) -> list[str]:
        """What falls outside the tolerances, one phrase each; empty when the run converged."""
        out = []
        if self.diverged[0] != self.diverged[1]:
            out.append(f"diverged {self.diverged[0]} vs {self.diverged[1]} at the fine step")
        if not self.max_angle_diff_deg <= MAX_ANGLE_DIFF_DEG:
            out.append(f"angle {self.max_angle_diff_deg:.3f} deg off at t={self.at_time_s:.3f} s")
        a, b = self.metrics.get("overshoot_pct"), self.fine_metrics.get("overshoot_pct")
        if (a is None) != (b is None) or (a is not None and abs(a - b) > MAX_OVERSHOOT_DIFF_PP):
            out.append(f"overshoot {a} vs {b} %")
        for key in COMPARED_TIMES:
            a, b = self.metrics.get(key), self.fine_metrics.get(key)
            if (a is None) != (b is None) or (a is not None and abs(a - b) > MAX_TIME_DIFF_FRACTION * b):
                out.append(f"{key} {a} vs {b}")
        return out


def compare_to_fine_step(cases: list[tuple[str, dict[str, float]]], controller: str, duration_s: float,
                         model_path: str | Path | None = None, factor: int = FINE_FACTOR) -> list[Convergence]:
    """Each (label, values) case at the model's step and at a ``factor``× smaller one.

    All cases run together in the batch engine (the same scheme as ``ArmSim``, tested).
    """
    model, _ = load_model(model_path)
    dt = CONTROL_PERIOD_S / physics_substeps(model, None, model_path or "models/elbow.xml")
    values = [v for _, v in cases]
    coarse = run_batch(values, controller, duration_s, model_path)
    fine = run_batch(values, controller, duration_s, model_path, physics_dt=dt / factor)
    out = []
    for i, (label, _) in enumerate(cases):
        n = min(len(coarse["time"]), len(fine["time"]))
        diff = np.abs(coarse["angle_deg"][:n, i] - fine["angle_deg"][:n, i])
        finite = np.isfinite(diff)
        k = int(np.argmax(np.where(finite, diff, -1.0))) if finite.any() else 0
        out.append(Convergence(
            label=label, controller=controller, physics_dt_ms=dt * 1e3, fine_dt_ms=dt / factor * 1e3,
            max_angle_diff_deg=float(diff[k]) if finite.any() else math.nan, at_time_s=float(coarse["time"][k]),
            metrics=_pick(coarse["metrics"][i]), fine_metrics=_pick(fine["metrics"][i]),
            diverged=(bool(coarse["diverged"][i]), bool(fine["diverged"][i])),
        ))
    return out


def compare_trials(runs: list[tuple[str, "Trial"]], duration_s: float,
                   model_path: str | Path | None = None) -> list[Convergence]:
    """:func:`compare_to_fine_step` for finished trials, labelled; grouped by controller."""
    by_controller: dict[str, list[int]] = {}
    for i, (_, trial) in enumerate(runs):
        by_controller.setdefault(trial.controller, []).append(i)
    out: list = [None] * len(runs)
    for controller, idx in by_controller.items():
        cases = [(runs[i][0], runs[i][1].values) for i in idx]
        for i, row in zip(idx, compare_to_fine_step(cases, controller, duration_s, model_path)):
            out[i] = row
    return out


def _pick(metrics: dict) -> dict:
    return {k: metrics.get(k) for k in COMPARED}


def _fmt(x) -> str:
    return "—" if x is None else f"{x:.3g}" if isinstance(x, float) else str(x)


def row_cells(r: Convergence, keys: tuple[str, ...]) -> str:
    """One run's markdown cells: controller, largest difference, each metric first / fine, verdict."""
    cells = [f"{_fmt(r.metrics[k])} / {_fmt(r.fine_metrics[k])}" for k in keys]
    verdict = "converged" if not r.failures() else "; ".join(r.failures())
    return (f"{r.controller} | {r.max_angle_diff_deg:.3f} at {r.at_time_s:.2f} s | "
            + " | ".join(cells) + f" | {verdict} |")


def table(rows: list[Convergence]) -> str:
    """Markdown table: the main metrics at the model's step and at the fine one."""
    lines = ["| case | controller | max angle diff (deg) | overshoot % | rise s | settling s | verdict |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r.label} | " + row_cells(r, ("overshoot_pct", "rise_time_s", "settling_time_s")) for r in rows]
    return "\n".join(lines)


def cmd_converge(args) -> int:
    from .cli import emit_json
    from .presets import PRESETS, preset_values

    names = args.presets or list(PRESETS)
    controllers = args.controllers or [c for c in CONTROLLERS if c != "constant"]
    for c in controllers:
        if c not in CONTROLLERS:
            raise P.ParamError(f"unknown controller '{c}'; choose from {', '.join(CONTROLLERS)}")
    sets = dict(P.parse_assignment(s) for s in args.sets)
    cases = [(n, P.resolve(preset_values(n), sets)) for n in names]
    rows = []
    with progress_bar(len(controllers), "converge", args.progress, unit="controllers") as advance:
        for c in controllers:
            rows += compare_to_fine_step(cases, c, args.duration, args.model)
            advance(1)
    bad = [r for r in rows if r.failures()]
    if args.json:
        emit_json(args, [asdict(r) | {"failures": r.failures()} for r in rows])
    else:
        print(f"each run at the model's step against the same run at a {FINE_FACTOR}x smaller one "
              f"({args.duration:g} s; first / fine)")
        print(table(rows))
        print(f"{len(rows) - len(bad)} of {len(rows)} runs converged")
    return 1 if bad else 0


def register_cli(sub) -> None:
    p = sub.add_parser("converge", help="compare runs with the same runs at a 20x smaller physics step")
    p.add_argument("--preset", dest="presets", action="append", metavar="NAME",
                   help="a preset to check (repeatable; default: all)")
    p.add_argument("--controller", dest="controllers", action="append", metavar="NAME",
                   help="a controller to check (repeatable; default: all but constant)")
    p.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter in every case")
    p.add_argument("--model", help="MJCF path (default: models/elbow.xml)")
    p.add_argument("--json", action="store_true", help="print one JSON array")
    add_progress_flag(p)
    p.set_defaults(func=cmd_converge)
