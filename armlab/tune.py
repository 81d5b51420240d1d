"""Tuning: parameter values that minimise a step-response objective over a set of scenarios.

A *trial* is one candidate (a value for each tuned parameter) run over every scenario, the
cartesian product of the scenario lists; its score is one number (below). The optimiser is
scipy's differential evolution with vectorised evaluation: each generation is one call with the
whole population, run as population × scenarios arms through the batch engine, the path sweeps
take (``sweep.run_chunk``), in chunks on an executor. It never runs more than ``budget`` trials.

Score of a trial, lower is better:
  objective = mean over scenarios (``itae``) or the worst scenario (``worst-itae``) of the
              objective's metric; a diverged scenario counts twice the metric's bound (the value
              of a run off by the whole joint range for the whole trial, ``bound``), a run that
              never settles counts the trial duration as its settling time;
  penalty   = bound × Σ over constraints and scenarios of max(0, metric − limit), in the metric's
              own unit (%, deg, sign changes, s); a steady-state error counts by its magnitude, a
              time that does not exist (never settled) as the duration; diverged scenarios
              already score 2 × bound and add no penalty.
  score     = objective + penalty (+ 1e-6 × the mean over scenarios, for ``worst-``).
A constraint violated by one unit costs as much as the worst possible run: a static penalty
that leaves the optimiser a slope back to the feasible set. The small mean term breaks the ties
of a worst-case objective: wherever the worst scenario does not change (a gate that never opens
for it), candidates are still told apart by how the other scenarios do.

:func:`optimise` is pure (no printing): a progress callback and a cancel flag let the CLI and a
lab tab drive it the same way. :func:`run_scenarios` reruns a setting as single trials, the
path ``armlab run`` takes, for the before/after report that ``armlab run --set ...`` reproduces.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import FIRST_COMPLETED, Executor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Iterator, Mapping, NamedTuple

import numpy as np

from . import params as P
from .cluster import CONNECT_TIMEOUT_S, WORKER_TIMEOUT_S, ClusterLost, ClusterWatch
from .controllers import CONTROLLERS, PLANT_GROUPS, in_plant_groups
from .metrics import KEYS
from .sweep import MAX_CHUNK, METRIC_COLUMNS, Axis, grid_points, run_chunk

ERROR_SPAN_DEG = P.BY_NAME["target_deg"].hi - P.BY_NAME["target_deg"].lo  # largest |e| in range
OBJECTIVE_METRICS = {"iae": "iae_deg_s", "itae": "itae_deg_s2", "settling": "settling_time_s"}
TIME_METRICS = ("rise_time_s", "settling_time_s", "settling_time_abs_s")  # None: not within the trial
SIGNED_METRICS = ("steady_state_error_deg",)  # constrained by magnitude
WORST_TIE_BREAK = 1e-6  # weight of the mean in a worst- objective's score
MIN_POPULATION = 5  # scipy's smallest population
POPULATION_PER_PARAM = 15  # scipy's default popsize
MIN_GENERATIONS = 10  # a small budget shrinks the population before the generations
POLL_S = 0.2  # how often a running generation looks at its cancel flag and its cluster
WORLD_GROUPS = ("model_error",)  # what the controller is not told: a scenario, never a gain


def gains(controller: str) -> tuple[str, ...]:
    """The parameters a tune of ``controller`` may choose from: those of its own groups, not the
    plant's (``in_plant_groups``, the rule the Sweep tab follows), not the model error it is
    not told of (a scenario), and no choices (an index is not a range to search)."""
    groups = getattr(CONTROLLERS.get(controller), "groups", ())
    return tuple(p.name for p in P.PARAMS if p.group in groups and not in_plant_groups(p.group)
                 and p.group not in WORLD_GROUPS and not p.choices)


@dataclass(frozen=True)
class Bound:
    name: str
    lo: float
    hi: float


@dataclass(frozen=True)
class Objective:
    name: str  # as given: "itae", "worst-itae", ...
    metric: str  # the per-scenario metric, a key of metrics.KEYS
    worst: bool  # the worst scenario's value, else the mean over scenarios


OBJECTIVES: dict[str, Objective] = {
    **{name: Objective(name, metric, False) for name, metric in OBJECTIVE_METRICS.items()},
    **{f"worst-{name}": Objective(f"worst-{name}", metric, True) for name, metric in OBJECTIVE_METRICS.items()},
}


@dataclass(frozen=True)
class Constraint:
    metric: str
    limit: float

    def __str__(self) -> str:
        return f"{self.metric}<={self.limit!r}"


def parse_tune(text: str) -> Bound:
    """'NAME=LO:HI' → a Bound, both ends inside the parameter's declared range, LO < HI."""
    name, sep, spec = text.partition("=")
    parts = spec.split(":")
    if not sep or len(parts) != 2:
        raise P.ParamError(f"malformed --tune '{text}': expected NAME=LO:HI, e.g. fepc.k_l=0:4")
    name = name.strip()
    lo, hi = P.check_value(name, parts[0].strip()), P.check_value(name, parts[1].strip())
    if not lo < hi:
        raise P.ParamError(f"--tune {name}: LO must be below HI, got {parts[0].strip()}:{parts[1].strip()}")
    return Bound(name, lo, hi)


def parse_scenario(text: str) -> Axis:
    """'NAME=V1,V2,...' → the values a scenario parameter takes, each validated."""
    name, sep, spec = text.partition("=")
    name = name.strip()
    items = [s.strip() for s in spec.split(",")]
    if not sep or not name or not all(items):
        raise P.ParamError(f"malformed --scenario '{text}': expected NAME=V1,V2,..., e.g. target_deg=40,75,110")
    return scenario_axis(name, items, f"--scenario {name}")


def scenario_axis(name: str, items: list[str], where: str) -> Axis:
    """The validated values ``items`` of scenario parameter ``name``; ``where`` starts a message."""
    values = tuple(P.check_value(name, s) for s in items)
    if len(set(values)) != len(values):
        raise P.ParamError(f"{where}: a value appears twice")
    return Axis(name, values)


def parse_constraint(text: str) -> Constraint:
    """'METRIC<=X' → a Constraint on one of the step-response metrics."""
    metric, sep, limit = text.partition("<=")
    metric = metric.strip()
    try:
        value = float(limit)
    except ValueError:
        value = math.nan
    if not sep or not metric or not math.isfinite(value):
        raise P.ParamError(f"malformed --constraint '{text}': expected METRIC<=X, e.g. overshoot_pct<=5")
    if metric not in KEYS:
        raise P.ParamError(f"--constraint: unknown metric '{metric}'; choose from {', '.join(KEYS)}")
    return Constraint(metric, value)


def parse_objective(name: str) -> Objective:
    try:
        return OBJECTIVES[name]
    except KeyError:
        raise P.ParamError(f"unknown objective '{name}'; choose from {', '.join(OBJECTIVES)}") from None


@dataclass(frozen=True)
class Score:
    score: float  # objective + penalty: what the optimiser minimises
    objective: float
    penalty: float
    diverged: int  # scenarios that diverged


@dataclass(frozen=True)
class TuneProblem:
    """What to tune, over which scenarios, for which objective. ``base`` is the resolved
    setting (defaults, preset, --set) every trial starts from; it gives the start values."""

    controller: str
    bounds: tuple[Bound, ...]
    base: Mapping[str, float]
    scenarios: tuple[Axis, ...] = ()
    duration_s: float = 10.0
    objective: Objective = OBJECTIVES["worst-itae"]
    constraints: tuple[Constraint, ...] = ()
    model_path: str | None = None

    def __post_init__(self) -> None:
        cls = CONTROLLERS.get(self.controller)
        if cls is None:
            raise P.ParamError(f"unknown controller '{self.controller}'; choose from {', '.join(CONTROLLERS)}")
        if not self.bounds:
            raise P.ParamError("give at least one --tune NAME=LO:HI")
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise P.ParamError(f"--duration must be a positive number of seconds, got {self.duration_s}")
        names = self.names + self.scenario_names
        for name in set(names):
            if names.count(name) > 1:
                raise P.ParamError(f"{name} is given more than once (--tune and --scenario parameters are distinct)")
        reads = set(cls.groups) | {g for g in PLANT_GROUPS if not g.endswith(".")}
        for b in self.bounds:
            group = P.BY_NAME[b.name].group
            if group not in cls.groups and not in_plant_groups(group):
                raise P.ParamError(f"--tune {b.name}: {self.controller} does not read it "
                                   f"(it reads the groups {', '.join(sorted(reads))}, muscle.*)")

    @property
    def names(self) -> list[str]:
        return [b.name for b in self.bounds]

    @property
    def scenario_names(self) -> list[str]:
        return [a.name for a in self.scenarios]

    @property
    def start(self) -> dict[str, float]:
        """The tuned parameters' values in ``base``: the setting before tuning."""
        return {n: float(self.base[n]) for n in self.names}

    def scenario_points(self) -> list[tuple[float, ...]]:
        return grid_points(list(self.scenarios))  # [()] without scenarios

    def scenario_dicts(self) -> list[dict[str, float]]:
        return [dict(zip(self.scenario_names, p)) for p in self.scenario_points()]

    @property
    def bound(self) -> float:
        """The objective metric of the worst run that stays in range: off by the whole joint
        range for the whole trial (deg·s, deg·s²), or never settled (s)."""
        t = self.duration_s
        return {"iae_deg_s": ERROR_SPAN_DEG * t, "itae_deg_s2": ERROR_SPAN_DEG * t * t / 2,
                "settling_time_s": t}[self.objective.metric]

    def scenario_value(self, m: Mapping) -> float:
        if m["diverged"]:
            return 2.0 * self.bound
        v = m[self.objective.metric]
        return self.duration_s if v is None else float(v)  # only a settling time can be None here

    def violation(self, m: Mapping) -> float:
        """Σ max(0, metric − limit) over the constraints for one scenario's metrics."""
        if m["diverged"]:
            return 0.0
        total = 0.0
        for c in self.constraints:
            v = m.get(c.metric)
            if v is None:
                if c.metric not in TIME_METRICS:
                    continue  # undefined (no step): nothing to constrain
                v = self.duration_s
            v = abs(v) if c.metric in SIGNED_METRICS else v
            total += max(0.0, float(v) - c.limit)
        return total

    def score(self, per_scenario: list[Mapping]) -> Score:
        """The trial's :class:`Score` from its metrics, one dict per scenario point."""
        values = [self.scenario_value(m) for m in per_scenario]
        mean = float(np.mean(values))
        objective = max(values) if self.objective.worst else mean
        penalty = self.bound * sum(self.violation(m) for m in per_scenario)
        tie = WORST_TIE_BREAK * mean if self.objective.worst else 0.0
        return Score(objective + penalty + tie, objective, penalty, sum(bool(m["diverged"]) for m in per_scenario))


@dataclass(frozen=True)
class TrialRecord:
    """One evaluated candidate: its values, its metrics per scenario point, its score."""

    index: int
    generation: int  # 0: the initial population
    values: dict[str, float]
    metrics: list[dict]
    score: Score


@dataclass(frozen=True)
class TuneResult:
    problem: TuneProblem
    best: TrialRecord  # the lowest score seen (the earliest of equals)
    history: list[TrialRecord]  # every trial, in the order run
    budget: int
    planned: int  # population × (generations + 1) ≤ budget
    population: int
    generations: int  # generations run after the initial population
    stopped: str  # "budget", "converged" (scipy's tolerance), "cancelled", "interrupted", "cluster lost"
    seed: int
    wall_s: float
    start: TrialRecord | None = None  # the start values, when inside the bounds (the first trial)
    reason: str = ""  # why it stopped early: the ClusterLost message

    @property
    def complete(self) -> bool:
        """Whether the search ran to its end (budget or scipy's tolerance), not stopped early."""
        return self.stopped in ("budget", "converged")


class Cancelled(Exception):
    """The cancel flag was raised while a generation ran."""


def plan(budget: int, n_params: int) -> tuple[int, int]:
    """(population, generations) for ``budget`` trials: scipy's 15 per parameter, fewer so
    that at least 10 generations fit, never below 5; trials = population × (generations + 1)."""
    if budget < 2 * MIN_POPULATION:
        raise P.ParamError(f"--budget must be at least {2 * MIN_POPULATION} trials "
                           f"(a population of {MIN_POPULATION} and one generation), got {budget}")
    population = max(MIN_POPULATION, min(POPULATION_PER_PARAM * n_params, budget // (MIN_GENERATIONS + 1)))
    return population, budget // population - 1


def _metrics(cells: list) -> dict:
    """A sweep row's metric cells as a dict; a trial that could not run (no metrics, its error
    in a last cell) counts as diverged."""
    m = dict(zip(METRIC_COLUMNS, cells))
    if m.get("diverged") is None:
        m["diverged"] = True
        m["error"] = str(cells[-1])  # run_chunk's rows always end with the error cell
    return m


def evaluate(problem: TuneProblem, candidates: list[tuple[float, ...]], executor: Executor | None = None,
             chunks: int = 1, cancel: Callable[[], bool] | None = None,
             on_done: Callable[[int], None] | None = None,
             watch: ClusterWatch | None = None) -> list[list[dict]]:
    """Metrics (one dict per scenario point) of each candidate (values of ``problem.names``).

    Candidates × scenarios arms run in ``chunks`` batches (fewer arms than ``MAX_CHUNK`` each),
    on ``executor`` or, without one, here. ``on_done(n)`` is told of each n candidates finished.
    With ``watch`` (a Dask executor's), a cluster that goes away raises ClusterLost in bounded
    time; chunks its scheduler dropped run again if it comes back first.
    """
    scen = problem.scenario_points()
    names = problem.names + problem.scenario_names
    base = dict(problem.base)
    per = max(1, MAX_CHUNK // len(scen))  # candidates per chunk, all of a candidate's scenarios in one
    size = min(per, math.ceil(len(candidates) / max(1, chunks)))
    groups = [candidates[i:i + size] for i in range(0, len(candidates), size)]
    jobs = [(problem.controller, problem.duration_s, base, names,
             [tuple(x) + p for x in group for p in scen], problem.model_path) for group in groups]
    results: list[list | None] = [None] * len(groups)

    def take(i: int, rows: list[list]) -> None:
        results[i] = [_metrics(r[len(names):]) for r in rows]
        if on_done:
            on_done(len(groups[i]))

    if executor is None:
        for i, job in enumerate(jobs):
            if cancel and cancel():
                raise Cancelled
            take(i, run_chunk(*job))
    else:
        futures = {executor.submit(run_chunk, *job): i for i, job in enumerate(jobs)}
        pending = set(futures)
        dropped: list[int] = []  # chunks a departed scheduler cancelled
        try:
            while pending or dropped:
                if dropped and watch.scheduler_up():  # it came back: run them again
                    for i in dropped:
                        fut = executor.submit(run_chunk, *jobs[i])
                        futures[fut] = i
                        pending.add(fut)
                    dropped.clear()
                if pending:
                    done, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
                else:
                    done = set()
                    time.sleep(POLL_S)
                for fut in done:
                    try:
                        rows = fut.result()
                    except Exception:
                        if watch is None or watch.scheduler_up():
                            raise  # the chunk itself failed
                        dropped.append(futures[fut])
                        continue
                    take(futures[fut], rows)
                if watch is not None:
                    watch.check()
                if cancel and cancel():
                    raise Cancelled
        finally:
            for fut in pending:
                fut.cancel()
    flat = [m for chunk in results for m in chunk]
    return [flat[i * len(scen):(i + 1) * len(scen)] for i in range(len(candidates))]


def optimise(problem: TuneProblem, budget: int, seed: int = 0, executor: Executor | None = None,
             chunks: int = 1, progress: Callable[[int, int, TrialRecord | None], None] | None = None,
             cancel: Callable[[], bool] | None = None, watch: ClusterWatch | None = None) -> TuneResult:
    """Differential evolution of ``problem.bounds`` for at most ``budget`` trials.

    ``progress(done, planned, best)`` after each finished chunk (best: None in the first
    generation, until it has finished); ``cancel()`` True stops within ``POLL_S`` (at the next
    chunk without an executor) and returns the best so far (``stopped="cancelled"``); so do
    Ctrl-C (``"interrupted"``) and, with ``watch``, a Dask cluster that goes away (``"cluster
    lost"``, its message in ``reason``). Stopped before the first generation finished, it
    raises instead (Cancelled, KeyboardInterrupt, ClusterLost). The start values, when inside
    the bounds, are the first candidate, so the best scores at most the start's score.
    The same problem, budget, seed and ``chunks`` give the same result.
    """
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    population, generations = plan(budget, len(problem.bounds))
    planned = population * (generations + 1)
    lo = np.array([b.lo for b in problem.bounds])
    hi = np.array([b.hi for b in problem.bounds])
    start = np.array(list(problem.start.values()))
    inside = bool(np.all((lo <= start) & (start <= hi)))
    init = lo + qmc.LatinHypercube(d=len(lo), rng=np.random.default_rng(seed)).random(population) * (hi - lo)
    if inside:
        init[0] = start
    history: list[TrialRecord] = []
    best: list[TrialRecord] = []  # [the best so far]
    t0 = time.perf_counter()

    def generation(xt: np.ndarray) -> np.ndarray:
        xs = np.atleast_2d(xt.T)
        if inside:  # scipy maps x0 through [0, 1] and back, which can move it by an ulp
            xs[np.all(np.abs(xs - start) <= 1e-12 * (hi - lo), axis=1)] = start
        candidates = [tuple(float(v) for v in x) for x in xs]
        gen = 0 if not history else history[-1].generation + 1
        done = [0]

        def on_done(n: int) -> None:
            done[0] += n
            if progress:
                progress(len(history) + done[0], planned, best[0] if best else None)

        metrics = evaluate(problem, candidates, executor, chunks, cancel, on_done, watch)
        scores = []
        for x, m in zip(candidates, metrics):
            rec = TrialRecord(len(history), gen, dict(zip(problem.names, x)), m, problem.score(m))
            history.append(rec)
            if not best or rec.score.score < best[0].score.score:
                best[:] = [rec]
            scores.append(rec.score.score)
        if progress:
            progress(len(history), planned, best[0])
        return np.array(scores)

    stopped, reason = "budget", ""
    try:
        res = differential_evolution(
            generation, list(zip(lo, hi)), maxiter=generations, init=init, rng=seed, polish=False,
            updating="deferred", vectorized=True, x0=start if inside else None)
        if res.nit < generations:
            stopped = "converged"
    except (Cancelled, KeyboardInterrupt, ClusterLost) as exc:
        if not history:
            raise
        stopped = {Cancelled: "cancelled", KeyboardInterrupt: "interrupted"}.get(type(exc), "cluster lost")
        reason = str(exc) if isinstance(exc, ClusterLost) else ""
    if not history:
        raise Cancelled("cancelled before the first trial finished")
    return TuneResult(problem, best[0], history, budget, planned, population,
                      history[-1].generation, stopped, seed, time.perf_counter() - t0,
                      history[0] if inside else None, reason)


@dataclass(frozen=True)
class ScenarioRun:
    """A setting run as a single trial (``armlab run``'s path) on one scenario point."""

    scenario: dict[str, float]
    values: dict[str, float]
    trial: object = field(repr=False)  # armlab.trial.Trial
    metrics: dict = field(default_factory=dict)


def run_scenarios(problem: TuneProblem, tuned: Mapping[str, float]) -> list[ScenarioRun]:
    """``tuned`` over ``problem.base`` on every scenario point, each as ``armlab run`` runs it."""
    from .metrics import trial_metrics
    from .trial import run_trial

    out = []
    for scenario in problem.scenario_dicts():
        values = P.resolve(problem.base, tuned, scenario)
        tr = run_trial(values, problem.controller, problem.duration_s, problem.model_path)
        out.append(ScenarioRun(scenario, values, tr, trial_metrics(tr)))
    return out


class Workers(NamedTuple):
    """Where the trials run: ``executor`` (None: in this process), chunks per generation, and
    the cluster's watch with ``--dask`` (None otherwise)."""

    executor: Executor | None
    chunks: int
    watch: ClusterWatch | None = None


@contextmanager
def open_executor(workers: int = 1, dask_address: str | None = None,
                  connect_timeout_s: float = CONNECT_TIMEOUT_S,
                  worker_timeout_s: float = WORKER_TIMEOUT_S) -> Iterator[Workers]:
    """:class:`Workers` on a Dask cluster (a chunk per worker thread), ``workers`` local
    processes, or none (in this process) for one worker."""
    if dask_address:
        from .cluster import dask_executor

        with dask_executor(dask_address, connect_timeout_s, worker_timeout_s) as dask:
            yield Workers(dask.executor, dask.threads, dask.watch)
    elif workers <= 1:
        yield Workers(None, 1)
    else:
        from .lifeline import process_pool, terminate_workers

        executor = process_pool(workers)
        try:
            yield Workers(executor, workers)
        except BaseException:
            terminate_workers(executor)  # a cancelled or failed tune does not wait for a chunk
            raise
        finally:
            executor.shutdown(wait=True, cancel_futures=True)
