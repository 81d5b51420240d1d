"""A tune run in the background of the lab, and its Apply, without viser.

:func:`armlab.tune.optimise` runs on a thread of this process, but every generation's arms run
in one worker *process*, so the live arm's thread keeps the interpreter (and a core) to itself;
the thread here only does differential evolution's bookkeeping. The worker is nice'd, so on a
busy machine the live arm wins the CPU. Cancel kills the worker at once and keeps the best so far.

Apply (:func:`apply_best`) runs the before and after settings as trials of the live loop,
through its commands (as a lesson does), keeps both on the session's shelf, then gives the live
arm the tuned gains.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

from .. import params as P
from ..lifeline import die_with_parent, terminate_workers
from ..tune import Cancelled, TrialRecord, TuneProblem, TuneResult, optimise, plan
from .lessons import Lesson, Side, run_lesson
from .loop import LabLoop
from .runs import RunShelf
from .sweep_runner import BACKGROUND_SLOTS  # sweeps and tunes share the spare cores

MAX_BUDGET = 400  # trials: minutes on one core; more is `armlab tune`'s job
DURATION_RANGE_S = (0.5, 20.0)
CHUNKS_PER_GENERATION = 4  # progress four times a generation
WORKER_NICE = 10


@dataclass(frozen=True)
class TuneState:
    """What the UI may show: progress, the best so far, and how it ended."""

    problem: TuneProblem | None = None
    planned: int = 0
    done: int = 0
    best: TrialRecord | None = None
    start: TrialRecord | None = None  # the before values' trial, once the first generation is in
    running: bool = False
    started_at: float = 0.0  # monotonic
    wall_s: float = 0.0
    stopped: str = ""  # TuneResult.stopped once it has ended
    error: str = ""
    result: TuneResult | None = None
    applying: bool = False
    applied: str = ""  # what the last Apply did, or why it failed

    @property
    def left_s(self) -> float:
        """Estimated wall seconds still to go (nan before the first chunk)."""
        if not self.running or self.done <= 0:
            return math.nan
        elapsed = time.monotonic() - self.started_at
        return elapsed / self.done * max(0, self.planned - self.done)


def _worker_init(parent_pid: int, nice: int) -> None:
    """In the tune's worker: die with the lab (armlab.lifeline), and let the live arm go first."""
    die_with_parent(parent_pid)
    try:
        os.nice(nice)
    except OSError:
        pass


def _tune_pool() -> ProcessPoolExecutor:
    """One worker process, spawned (the lab runs threads), as lifeline.process_pool but nice'd."""
    return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init, initargs=(os.getpid(), WORKER_NICE))


class BackgroundTune:
    """One tune at a time, on a thread that hands the arms to a worker process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = TuneState()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self._apply_thread: threading.Thread | None = None
        self._stop = threading.Event()  # the session is closing: an Apply stops between runs

    def start(self, problem: TuneProblem, budget: int, seed: int = 0) -> int:
        """Validate and start; the planned trials. Raises ParamError (one line) when it cannot."""
        if budget > MAX_BUDGET:
            raise P.ParamError(f"a budget of {budget} trials is more than the lab runs ({MAX_BUDGET}); "
                               "use `armlab tune`")
        lo, hi = DURATION_RANGE_S
        if not (lo <= problem.duration_s <= hi):
            raise P.ParamError(f"trial duration {problem.duration_s:g} s is outside [{lo:g}, {hi:g}] s")
        population, generations = plan(budget, len(problem.bounds))  # ParamError for a tiny budget
        with self._lock:
            if self._state.running or self._state.applying:
                raise P.ParamError("a tune is already running" if self._state.running else "Apply is running")
            if not BACKGROUND_SLOTS.acquire(blocking=False):
                raise P.ParamError("the server's background slots are busy with other sweeps or tunes "
                                   "(each takes a CPU core from the live arms); try again shortly")
            planned = population * (generations + 1)
            self._state = TuneState(problem=problem, planned=planned, running=True, started_at=time.monotonic())
        self._cancel.clear()
        self._thread = threading.Thread(target=self._run, args=(problem, budget, seed),
                                        name="armlab-tune", daemon=True)
        self._thread.start()
        return planned

    def _run(self, problem: TuneProblem, budget: int, seed: int) -> None:
        def progress(done: int, planned: int, best: TrialRecord | None) -> None:
            with self._lock:
                self._state = replace(self._state, done=done, best=best or self._state.best)

        result, error = None, ""
        pool = _tune_pool()
        try:
            result = optimise(problem, budget, seed, pool, CHUNKS_PER_GENERATION, progress=progress,
                              cancel=self._cancel.is_set)
        except Cancelled:
            error = "cancelled before the first generation finished"
        except Exception as exc:  # the lab must stay up; the user sees why
            error = f"tune failed: {type(exc).__name__}: {exc}"
        finally:
            if result is None or not result.complete:
                terminate_workers(pool)  # a cancelled chunk is not waited for
            pool.shutdown(wait=True, cancel_futures=True)
            BACKGROUND_SLOTS.release()
        with self._lock:
            s = self._state
            self._state = replace(
                s, running=False, error=error, result=result,
                wall_s=result.wall_s if result else time.monotonic() - s.started_at,
                stopped=result.stopped if result else "cancelled" if self._cancel.is_set() else "failed",
                done=len(result.history) if result else s.done,
                best=result.best if result else s.best, start=result.start if result else None)

    def cancel(self) -> None:
        self._cancel.set()

    def state(self) -> TuneState:
        with self._lock:
            return self._state

    def apply(self, loop: LabLoop, shelf: RunShelf) -> None:
        """Start :func:`apply_best` of the last result on a thread; ParamError when there is none."""
        with self._lock:
            s = self._state
            if s.running or s.applying:
                raise P.ParamError("wait for the tune to finish (or cancel it) first" if s.running
                                   else "Apply is already running")
            if s.result is None:
                raise P.ParamError("no tune result yet: run a tune first")
            self._state = replace(s, applying=True, applied="")
        self._apply_thread = threading.Thread(target=self._apply, args=(s.result, loop, shelf),
                                              name="armlab-tune-apply", daemon=True)
        self._apply_thread.start()

    def _apply(self, result: TuneResult, loop: LabLoop, shelf: RunShelf) -> None:
        try:
            text = "kept " + " and ".join(apply_best(result, loop, shelf, stop=self._stop))
        except P.ParamError as exc:
            text = f"not applied: {exc}"
        except Exception as exc:  # the lab must stay up
            text = f"not applied: {type(exc).__name__}: {exc}"
        with self._lock:
            self._state = replace(self._state, applying=False, applied=text)

    def join(self, timeout: float | None = None) -> None:
        for t in (self._thread, self._apply_thread):
            if t is not None:
                t.join(timeout)

    def close(self) -> None:
        self.cancel()
        self._stop.set()
        self.join(10.0)


def showcase_scenario(result: TuneResult) -> dict[str, float]:
    """The scenario the before/after runs are shown on: where the before values score worst
    (the first trial is the before values when they lie in the ranges), else where the best does
    — the case the tune had most to improve, and the one a worst- objective is about."""
    problem = result.problem
    record = result.start if result.start is not None else result.best
    values = [problem.scenario_value(m) for m in record.metrics]
    return problem.scenario_dicts()[max(range(len(values)), key=values.__getitem__)]


def scenario_label(scenario: dict[str, float]) -> str:
    """'110°, 0.3 kg unknown': a scenario in a kept run's name."""
    said = {"target_deg": "{:g}°", "model_error.payload_kg": "{:g} kg unknown"}
    return ", ".join(said.get(k, k + "={:g}").format(v) for k, v in scenario.items())


def apply_best(result: TuneResult, loop: LabLoop, shelf: RunShelf, timeout_s: float = 120.0,
               stop: threading.Event | None = None) -> list[str]:
    """Run the setting the tune started from and the tuned one on :func:`showcase_scenario`
    for the tune's duration, keep both runs (making room on the shelf), then give the live arm
    its setting before Apply with the tuned values, playing if it was. The kept runs' names."""
    problem = result.problem
    scenario = showcase_scenario(result)
    where = f" · {scenario_label(scenario)}" if scenario else ""
    before = P.resolve(problem.base, scenario)
    after = P.resolve(problem.base, scenario, result.best.values)
    change = ""
    if result.start is not None and result.start.score.objective > 0:
        pct = 100.0 * (result.best.score.objective - result.start.score.objective) / result.start.score.objective
        change = f" {pct:+.0f} %"
    lesson = Lesson(f"tune of {problem.controller}", "",
                    (Side(f"before tune{where}", problem.controller, before),
                     Side(f"after tune ({problem.objective.name}{change}){where}", problem.controller, after)),
                    duration_s=problem.duration_s)
    live = loop.status()
    kept = run_lesson(lesson, loop, shelf, timeout_s, stop=stop)
    loop.set_params({**live.values, **result.best.values}, problem.controller)
    if live.playing:
        loop.play()
    return kept
