"""One-click lessons: two or three runs of the paper's comparisons, run at full speed and kept.

A lesson is data: a name, one line on what to look at, and its sides (label, controller,
parameter overrides on top of the defaults), so names and settings can be adjusted here alone.
:func:`run_lesson` drives a :class:`LabLoop` through the loop's own commands (never its state)
and keeps each side on a :class:`RunShelf`; no viser here.
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import params as P
from ..presets import PRESETS
from .loop import LabLoop
from .runs import MAX_KEPT, RunShelf


@dataclass(frozen=True)
class Side:
    label: str  # the kept run's name
    controller: str
    overrides: dict[str, float]


@dataclass(frozen=True)
class Lesson:
    name: str
    look_at: str  # one line: what the comparison shows
    sides: tuple[Side, ...]
    duration_s: float = 5.0


def _preset(name: str, **more: float) -> dict[str, float]:
    return {**PRESETS[name].values, **more}


UNKNOWN_KG = 0.5  # the payload EPC's predictor is not told about in the model-error lesson

LESSONS: tuple[Lesson, ...] = (
    Lesson("EPC vs FEPC (fig11)",
           "FEPC's muscle-length feedback damps EPC's swing past the target: less overshoot, sooner settled.",
           (Side("EPC · fig11", "epc", _preset("fig11")),
            Side("FEPC · fig11", "fepc", _preset("fig11")))),
    Lesson(f"EPC vs EPC+GSC with an unknown {UNKNOWN_KG:g} kg payload",
           "EPC's model does not know the payload, so it settles short of the target; GSC's integrator "
           "closes the gap once the error is inside its gate.",
           (Side(f"EPC · {UNKNOWN_KG:g} kg unknown", "epc", _preset("fig7", **{"model_error.payload_kg": UNKNOWN_KG})),
            Side(f"EPC+GSC · {UNKNOWN_KG:g} kg unknown", "epc-gsc",
                 _preset("fig7", **{"model_error.payload_kg": UNKNOWN_KG}))),
           duration_s=8.0),
    Lesson("Friction 0 vs 0.1 N·m (C1)",
           "Without joint friction EPC keeps oscillating around the target; 0.1 N·m of dry friction stops it.",
           (Side("EPC · friction 0", "epc", _preset("fig6", friction_loss=0.0)),
            Side("EPC · friction 0.1", "epc", _preset("fig6", friction_loss=0.1))),
           duration_s=8.0),
    Lesson("Gated vs ungated GSC (C4)",
           "Gated, the PID acts only near the target and ends closer to it; ungated (gate 130°) it "
           "integrates the whole rise and overshoots.",
           (Side("EPC+GSC · gate 5°", "epc-gsc", _preset("fig8", **{"gsc.gate_deg": 5.0})),
            Side("EPC+GSC · ungated", "epc-gsc", _preset("fig8", **{"gsc.gate_deg": 130.0}))),
           duration_s=8.0),
    Lesson("FEPC+GSC vs the two schemes (C7)",
           "FEPC and GSC at once fight each other; the segmented schemes hand over from one to the other "
           "and settle.",
           (Side("FEPC+GSC at once", "fepc-gsc", _preset("fig12")),
            Side("Scheme 1: freeze, then GSC", "fepc-freeze-gsc", _preset("fig12")),
            Side("Scheme 2: FEPC, then GSC", "fepc-then-gsc", _preset("fig12")))),
)

BY_NAME = {lesson.name: lesson for lesson in LESSONS}

for _lesson in LESSONS:  # a lesson naming an undeclared value or controller is a bug here
    assert len(_lesson.sides) <= MAX_KEPT, _lesson.name
    for _side in _lesson.sides:
        P.resolve(_side.overrides)


def run_lesson(lesson: Lesson, loop: LabLoop, shelf: RunShelf, timeout_s: float = 120.0,
               stop=None) -> list[str]:
    """Run every side as a trial and keep it under its label; the names kept. Makes room on the
    shelf by removing the oldest kept runs. Raises ParamError (one line) when a side fails."""
    while len(shelf.runs()) > MAX_KEPT - len(lesson.sides):
        shelf.remove(shelf.runs()[0].key)
    kept = []
    for side in lesson.sides:
        if stop is not None and stop.is_set():
            break
        loop.set_params(dict(side.overrides), side.controller)
        before = loop.status().version
        loop.run_trial(lesson.duration_s)
        done = loop.wait_for(lambda s: s.version > before and s.controller == side.controller
                             and not s.trial_running and (s.whole_run or bool(s.paused_reason)), timeout_s)
        s = loop.status()
        if not done or not s.whole_run:
            raise P.ParamError(f"lesson '{lesson.name}': {side.label} did not finish"
                               + (f" ({s.paused_reason})" if s.paused_reason else ""))
        columns, rows = loop.record.table()
        shelf.keep(columns, rows, side.controller, s.values, loop.step_metrics(), loop.disturbance_metrics(),
                   name=side.label)
        kept.append(side.label)
    return kept
