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


GATE = {mode: {"gsc.gate_mode": float(i)} for i, mode in enumerate(P.GATE_MODES)}
MODEL_ERROR = PRESETS["fig7-model-error"].values  # the fig7 plant carrying 0.3 kg EPC is not told of

# Each look_at line was checked against a run of its sides (numbers at the converged step).
LESSONS: tuple[Lesson, ...] = (
    Lesson("EPC vs FEPC (fig11)",
           "FEPC's fiber-velocity feedback damps EPC's swing past the target: about 1 % overshoot instead "
           "of 24 %, settled in 0.4 s.",
           (Side("EPC · fig11", "epc", _preset("fig11")),
            Side("FEPC · fig11", "fepc", _preset("fig11")))),
    Lesson("EPC vs EPC+GSC with an unknown 0.3 kg payload",
           "EPC's model does not know the payload, so the arm stops 16° short; once it has settled the PID "
           "engages and its integrator closes the gap (Table 1's small band is slow: 0.6° left at 20 s).",
           (Side("EPC · 0.3 kg unknown", "epc", dict(MODEL_ERROR)),
            Side("EPC+GSC · 0.3 kg unknown", "epc-gsc", dict(MODEL_ERROR))),
           duration_s=20.0),
    Lesson("Friction 0 vs 0.1 N·m (C1)",
           "Without joint friction EPC swings past the target and back twice before it settles; with "
           "0.1 N·m of dry friction it swings once and stops a little off (the friction dead band).",
           (Side("EPC · friction 0", "epc", _preset("fig6", friction_loss=0.0)),
            Side("EPC · friction 0.1", "epc", _preset("fig6", friction_loss=0.1))),
           duration_s=8.0),
    Lesson("Gated vs ungated GSC (C4)",
           "Ungated, the PID integrates the whole rise and overshoots 76 %; gated, EPC drives the rise and "
           "the PID only removes what is left (the settle gate latches mid-swing on this plant).",
           (Side("EPC+GSC · settle gate", "epc-gsc", _preset("fig8", **GATE["settle"])),
            Side("EPC+GSC · error-only gate", "epc-gsc", _preset("fig8", **GATE["error"])),
            Side("EPC+GSC · ungated", "epc-gsc", _preset("fig8", **GATE["ungated"]))),
           duration_s=8.0),
    Lesson("FEPC+GSC vs the two schemes (C7)",
           "On this plant all three settle within half a second with about 2 % overshoot: FEPC and GSC at "
           "once are not unstable here, unlike in the paper; compare the last tenths of a degree.",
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
        run = loop.current_run()
        shelf.keep(run.columns, run.rows, run.controller, run.values, run.step_metrics,
                   run.disturbance_metrics, name=side.label)
        kept.append(side.label)
    return kept
