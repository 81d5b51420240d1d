"""One-click lessons: every side runs as a full trial and is kept under its label."""

import pytest

from armlab.controllers import CONTROLLERS
from armlab.lab.lessons import BY_NAME, LESSONS, run_lesson
from armlab.lab.loop import LabLoop
from armlab.lab.runs import MAX_KEPT, RunShelf


def test_lessons_are_well_formed():
    assert len({lesson.name for lesson in LESSONS}) == len(LESSONS)
    for lesson in LESSONS:
        assert 2 <= len(lesson.sides) <= MAX_KEPT and lesson.look_at
        assert all(side.controller in CONTROLLERS for side in lesson.sides)
        assert len({side.label for side in lesson.sides}) == len(lesson.sides)


def test_epc_vs_fepc_lesson_keeps_both_runs_and_shows_the_claim():
    lesson = BY_NAME["EPC vs FEPC (fig11)"]
    loop, shelf = LabLoop(controller="constant").start(), RunShelf()
    try:
        for _ in range(MAX_KEPT - 1):  # a nearly full shelf: the oldest make room
            shelf.keep(["time", "angle"], [[0.0, 0.0], [0.01, 0.0]], "constant", loop.status().values)
        kept = run_lesson(lesson, loop, shelf)
    finally:
        loop.stop()
    runs = shelf.runs()
    assert kept == [side.label for side in lesson.sides]
    assert [r.name for r in runs[-2:]] == kept and len(runs) == MAX_KEPT
    for run, side in zip(runs[-2:], lesson.sides):
        assert run.controller == side.controller
        assert run.column("time")[-1] == pytest.approx(lesson.duration_s, abs=0.011)  # the whole trial
        assert all(run.values[k] == v for k, v in side.overrides.items())
    epc, fepc = runs[-2].metrics, runs[-1].metrics
    # what the lesson tells the student to look at: FEPC swings past the target less than EPC
    assert fepc["overshoot_pct"] < epc["overshoot_pct"]
