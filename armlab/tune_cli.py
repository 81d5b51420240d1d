"""``armlab tune``: the command line around :func:`armlab.tune.optimise` — arguments, the
progress bar, the before/after table, ``--json`` and the files of ``--out``.

A tune stopped early (Ctrl-C, a Dask cluster gone) keeps what it did: the best so far as the
search scored it (not run again: whoever pressed Ctrl-C wants out), and with ``--out`` the
history, the parameter file and tune.json of those trials; it exits non-zero.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shlex
import sys
from pathlib import Path

from . import params as P
from .cluster import CONNECT_TIMEOUT_S, WORKER_TIMEOUT_S, ClusterLost
from .progress import add_progress_flag, progress_bar
from .tune import (OBJECTIVES, TuneProblem, TuneResult, open_executor, optimise, parse_constraint,
                   parse_objective, parse_scenario, parse_tune, plan, run_scenarios)

DEFAULT_OBJECTIVE = "worst-itae"
MAX_TRIALS = 10_000  # --max-trials' default: a bigger budget is more often a typo than a plan
INTERRUPTED = 130  # the shell's code for a command ended by SIGINT
TABLE_METRICS = ("iae_deg_s", "itae_deg_s2", "settling_time_s", "overshoot_pct", "oscillations",
                 "steady_state_error_deg", "diverged")


def problem_from_args(args) -> TuneProblem:
    from .cli import preset_controller, resolve_values

    controller = args.controller or preset_controller(args.preset)
    if controller is None:
        raise P.ParamError("give --controller NAME (or a --preset that shows one)")
    return TuneProblem(
        controller=controller,
        bounds=tuple(parse_tune(t) for t in args.tune),
        base=resolve_values(args),
        scenarios=tuple(parse_scenario(s) for s in args.scenario),
        duration_s=args.duration,
        objective=parse_objective(args.objective),
        constraints=tuple(parse_constraint(c) for c in args.constraint),
        model_path=args.model,
    )


def reproduce_commands(args, problem: TuneProblem, best: dict[str, float]) -> list[str]:
    """One ``armlab run`` per scenario that reruns the tuned setting; values in full precision."""
    sets = dict(P.parse_assignment(s) for s in args.sets)
    head = ["armlab", "run", "--controller", problem.controller, "--duration", repr(problem.duration_s)]
    head += ["--preset", args.preset] if args.preset else []
    head += ["--model", args.model] if args.model else []
    out = []
    for scenario in problem.scenario_dicts():
        values = {**sets, **best, **scenario}
        out.append(shlex.join(head + [a for k, v in values.items() for a in ("--set", f"{k}={v!r}")] + ["--json"]))
    return out


def _label(scenario: dict[str, float]) -> str:
    return " ".join(f"{k}={v:g}" for k, v in scenario.items()) or "(base)"


def _cell(v) -> str:
    if v is None:
        return "—"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def _side(problem: TuneProblem, runs) -> dict:
    s = problem.score([r.metrics for r in runs])
    return {"objective": s.objective, "penalty": s.penalty, "score": s.score, "diverged": s.diverged,
            "scenarios": [{"scenario": r.scenario, "metrics": r.metrics} for r in runs]}


def _searched(score) -> dict:
    return {"objective": score.objective, "penalty": score.penalty, "score": score.score,
            "diverged": score.diverged}


def partial_document(args, result: TuneResult) -> dict:
    """tune.json of a tune stopped early: what the search measured (batch engine), no reruns."""
    doc = {k: v for k, v in document(args, result, None, None).items()
           if k not in ("before", "after", "improvement_pct")}
    start = result.start.score if result.start is not None else None
    doc.update({"interrupted": True, "reason": result.reason, "planned": result.planned,
                "best_searched": _searched(result.best.score),
                "start_searched": _searched(start) if start is not None else None})
    return doc


def document(args, result: TuneResult, before, after) -> dict:
    """What ``--json`` prints and ``--out`` keeps as tune.json (``before``/``after``: the
    reruns; None for :func:`partial_document`)."""
    problem = result.problem
    b = _side(problem, before) if before is not None else {"objective": 0.0}
    a = _side(problem, after) if after is not None else {"objective": 0.0}
    gain = 100.0 * (b["objective"] - a["objective"]) / b["objective"] if b["objective"] else None
    return {
        "controller": problem.controller,
        "objective": problem.objective.name,
        "metric": problem.objective.metric,
        "constraints": [str(c) for c in problem.constraints],
        "tune": {x.name: [x.lo, x.hi] for x in problem.bounds},
        "scenarios": problem.scenario_dicts(),
        "duration_s": problem.duration_s,
        "start": problem.start,
        "start_in_bounds": result.start is not None,
        "best": result.best.values,
        "search_score": result.best.score.score,  # the batch engine's, equal to rounding
        "before": b,
        "after": a,
        "improvement_pct": gain,
        "trials": len(result.history),
        "budget": result.budget,
        "population": result.population,
        "generations": result.generations,
        "stopped": result.stopped,
        "seed": result.seed,
        "wall_s": round(result.wall_s, 3),
        "reproduce": reproduce_commands(args, problem, result.best.values),
    }


def report_text(doc: dict) -> str:
    lines = [f"tuned {doc['controller']} over {len(doc['scenarios'])} scenario(s) of {doc['duration_s']:g} s, "
             f"objective {doc['objective']} ({doc['metric']})"
             + (f", constraints {', '.join(doc['constraints'])}" if doc["constraints"] else "")]
    rows = [["parameter", "before", "best", "range"]]
    rows += [[n, repr(doc["start"][n]), repr(v), f"[{doc['tune'][n][0]:g}, {doc['tune'][n][1]:g}]"]
             for n, v in doc["best"].items()]
    lines += [_table(rows), ""]
    b, a = doc["before"], doc["after"]
    change = f" ({-doc['improvement_pct']:+.1f} %)" if doc["improvement_pct"] is not None else ""
    lines.append(f"objective {doc['objective']}: before {b['objective']:.6g}, after {a['objective']:.6g}{change}"
                 + (f"; penalty before {b['penalty']:.4g}, after {a['penalty']:.4g}" if doc["constraints"] else ""))
    lines.append(f"{doc['trials']} trials of a budget of {doc['budget']} (population {doc['population']}, "
                 f"{doc['generations']} generations, stopped: {doc['stopped']}), {doc['wall_s']:.1f} s")
    if not doc["start_in_bounds"]:
        lines.append("note: the before values lie outside the --tune ranges, so the search did not start from them")
    extra = [c.split("<=")[0] for c in doc["constraints"]]
    metrics = [m for m in TABLE_METRICS if m != doc["metric"]] + [m for m in extra if m not in TABLE_METRICS]
    metrics = [doc["metric"]] + list(dict.fromkeys(metrics))
    rows = [["scenario", "run", *metrics]]
    for sb, sa in zip(b["scenarios"], a["scenarios"]):
        for name, side in (("before", sb), ("after", sa)):
            rows.append([_label(side["scenario"]) if name == "before" else "", name,
                         *(_cell(side["metrics"].get(m)) for m in metrics)])
    lines += ["", _table(rows), "", "reproduce a scenario with:", doc["reproduce"][0]]
    return "\n".join(lines)


def write_history(path: Path, result: TuneResult) -> None:
    """One row per trial: its values (full precision), score parts, and its objective metric
    per scenario."""
    problem = result.problem
    labels = [_label(s) for s in problem.scenario_dicts()]
    metric = problem.objective.metric
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["trial", "generation", *problem.names, "score", "objective", "penalty",
                    "diverged_scenarios", *(f"{metric}@{lab}" for lab in labels)])
        for r in result.history:
            w.writerow([r.index, r.generation, *r.values.values(), r.score.score, r.score.objective,
                        r.score.penalty, r.score.diverged, *(m.get(metric) for m in r.metrics)])


def partial_text(doc: dict) -> str:
    """The report of a tune stopped early: the best values and the objective as searched."""
    rows = [["parameter", "before", "best so far", "range"]]
    rows += [[n, repr(doc["start"][n]), repr(v), f"[{doc['tune'][n][0]:g}, {doc['tune'][n][1]:g}]"]
             for n, v in doc["best"].items()]
    best, start = doc["best_searched"], doc["start_searched"]
    was = f"start {start['objective']:.6g}, " if start else ""
    return "\n".join([
        f"{doc['stopped']} after {doc['trials']} of {doc['planned']} trials ({doc['generations']} generations); "
        f"the best so far, as the search scored it (not run again):", _table(rows), "",
        f"objective {doc['objective']}: {was}best so far {best['objective']:.6g}"
        + (f"; penalty {best['penalty']:.4g}" if doc["constraints"] else ""),
        "", "reproduce a scenario with:", doc["reproduce"][0]])


def write_outputs(out: Path, doc: dict, result: TuneResult, before=None, after=None) -> dict[str, str]:
    """history.csv, params.json, tune.json and (with the reruns) before_after.png in ``out``."""
    from .lab.exchange import params_json

    files = {"history": out / "history.csv", "params": out / "params.json", "report": out / "tune.json"}
    write_history(files["history"], result)
    after_values = P.resolve(result.problem.base, result.best.values)
    files["params"].write_text(params_json(after_values, result.problem.controller))
    if before is not None:  # a tune stopped early ran nothing again to draw
        from .figures import plot_tune  # imports matplotlib (the [report] extra) only when it draws

        try:
            files["figure"] = plot_tune(out / "before_after.png", before, after,
                                        f"{doc['controller']}: {doc['objective']} {doc['before']['objective']:.4g}"
                                        f" → {doc['after']['objective']:.4g}")
        except ImportError:
            print("armlab: before/after figure skipped: pip install 'armlab[report]' for matplotlib",
                  file=sys.stderr)
    paths = {k: str(v) for k, v in files.items()}
    files["report"].write_text(json.dumps({**doc, "files": paths}, indent=1))
    return paths


class _StoppedEarly(Exception):
    """Leaves the executor's block with a result, so that local workers are killed, not awaited."""

    def __init__(self, result: TuneResult):
        self.result = result


def _check_args(args) -> None:
    if args.workers < 0:
        raise P.ParamError(f"--workers must be 0 (the core count) or more, got {args.workers}")
    if args.workers and args.dask:
        raise P.ParamError("give --workers or --dask, not both")
    if args.seed < 0:
        raise P.ParamError(f"--seed must be 0 or more, got {args.seed}")
    for flag, v in (("--connect-timeout", args.connect_timeout), ("--worker-timeout", args.worker_timeout)):
        if not (v > 0 and math.isfinite(v)):
            raise P.ParamError(f"{flag} must be a positive number of seconds, got {v}")


def estimate_text(args, problem: TuneProblem, population: int, trials: int, workers: int) -> str:
    """'about 8 min on 2 local workers (0.61 s per trial of 6 scenarios, measured)': one
    generation's batch (population × scenarios arms, as the search runs them) timed briefly."""
    import numpy as np

    from .sweep import MAX_CHUNK, Axis, duration_text, estimate

    n = len(problem.scenario_points())
    first = problem.bounds[0]
    spread = Axis(first.name, tuple(float(x) for x in np.linspace(first.lo, first.hi, population)))

    def timed(sim_s: float) -> float:  # wall s per arm of the batch for sim_s simulated seconds
        return estimate(problem.controller, [spread, *problem.scenarios], dict(problem.base), sim_s,
                        problem.model_path, sample=min(MAX_CHUNK, population * n), sample_s=sim_s)

    timed(0.05)  # imports and first-call costs out of the way
    short, long = timed(0.5), timed(2.0)  # a setup cost plus a cost per simulated second
    per_s = max(0.0, (long - short) / 1.5)
    per_trial = n * (max(0.0, short - 0.5 * per_s) + per_s * problem.duration_s)
    where = "per worker thread of the cluster" if args.dask else f"on {workers} local workers"
    total = per_trial * trials / (1 if args.dask else workers)
    return (f"about {duration_text(total)} {where} ({per_trial:.3g} s per trial of {n} scenario(s) "
            f"of {problem.duration_s:g} s, measured)")


def _show(args, doc: dict, text) -> None:
    """The report on stdout: one JSON document with --json, else ``text(doc)`` and the files."""
    if args.json:
        from .cli import emit_json

        emit_json(args, doc)
        return
    print(text(doc))
    for name, path in doc.get("files", {}).items():
        print(f"{name}: {path}")


def _stopped_early(args, result: TuneResult, out: Path | None) -> int:
    """Report a tune that did not finish, keep its files; the exit code."""
    doc = partial_document(args, result)
    if out is not None:
        doc["files"] = write_outputs(out, doc, result)
    kept = f"; its {doc['trials']} trials are in {out}" if out is not None else ""
    if result.stopped == "cluster lost":
        best = ", ".join(f"{k}={v:.6g}" for k, v in result.best.values.items())
        print(f"armlab: tune stopped: {result.reason}; best of {doc['trials']} trials so far: {best} "
              f"({doc['objective']} {result.best.score.objective:.6g}){kept}", file=sys.stderr)
        return 1
    _show(args, doc, partial_text)
    print(f"\narmlab: tune interrupted after {doc['trials']} of {doc['planned']} trials: the best so far is "
          f"{'in the JSON above' if args.json else 'above'}{kept}", file=sys.stderr)
    return INTERRUPTED


def cmd_tune(args) -> int:
    problem = problem_from_args(args)
    _check_args(args)
    population, generations = plan(args.budget, len(problem.bounds))  # a bad budget fails here
    planned = population * (generations + 1)
    workers = args.workers or os.cpu_count() or 1
    if args.dry_run or args.budget > args.max_trials:  # measured, so the user can judge what they asked for
        guess = estimate_text(args, problem, population, planned, workers)
        if not args.dry_run:
            raise P.ParamError(f"--budget {args.budget} is more than --max-trials {args.max_trials}: {guess}; "
                               "lower --budget or raise --max-trials")
        print(f"{planned} trials ({population} candidates × {generations + 1} generations) of "
              f"{len(problem.scenario_points())} scenario(s): {guess}"
              + (f"; more than --max-trials {args.max_trials}" if args.budget > args.max_trials else ""))
        return 0
    out = Path(args.out) if args.out else None
    if out is not None:
        if not out.parent.is_dir():
            raise P.ParamError(f"--out {out}: folder {out.parent} does not exist")
        out.mkdir(exist_ok=True)
    seen = [0]  # trials the bar has been told of

    def progress(done: int, planned: int, best) -> None:
        advance(done - seen[0])
        seen[0] = done

    try:
        with open_executor(workers, args.dask, args.connect_timeout, args.worker_timeout) as pool, \
                progress_bar(planned, "tune", args.progress) as advance:
            result = optimise(problem, args.budget, args.seed, pool.executor, pool.chunks, progress=progress,
                              watch=pool.watch)
            if not result.complete:
                raise _StoppedEarly(result)
    except _StoppedEarly as stop:
        return _stopped_early(args, stop.result, out)
    except KeyboardInterrupt:
        print("\ninterrupted before the first generation finished: nothing tuned", file=sys.stderr)
        return INTERRUPTED
    except ClusterLost as exc:
        print(f"armlab: tune stopped: {exc}; no generation had finished: nothing tuned", file=sys.stderr)
        return 1
    before = run_scenarios(problem, problem.start)
    after = run_scenarios(problem, result.best.values)
    doc = document(args, result, before, after)
    if out is not None:
        doc["files"] = write_outputs(out, doc, result, before, after)
    _show(args, doc, report_text)
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("tune", help="tune parameters for a step-response objective over scenarios")
    p.add_argument("--controller", help="controller to tune (default: the preset's)")
    p.add_argument("--tune", action="append", default=[], metavar="NAME=LO:HI",
                   help="a parameter to tune and its range (repeatable)")
    p.add_argument("--scenario", action="append", default=[], metavar="NAME=V1,V2,...",
                   help="values a parameter takes across scenarios; lists combine as a product (repeatable)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds per scenario (default 10)")
    p.add_argument("--objective", default=DEFAULT_OBJECTIVE,
                   help=f"one of: {', '.join(OBJECTIVES)} (default {DEFAULT_OBJECTIVE})")
    p.add_argument("--constraint", action="append", default=[], metavar="METRIC<=X",
                   help="a limit on a metric in every scenario, by penalty (repeatable)")
    p.add_argument("--budget", type=int, default=300, help="most trials (candidate × all scenarios) to run")
    p.add_argument("--seed", type=int, default=0, help="random seed of the optimiser (default 0)")
    p.add_argument("--workers", type=int, default=0, help="local processes (default: core count)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the trials on this Dask scheduler instead")
    p.add_argument("--connect-timeout", type=float, default=CONNECT_TIMEOUT_S, metavar="S",
                   help=f"with --dask: give up on a scheduler that does not answer for S s (default {CONNECT_TIMEOUT_S:g})")
    p.add_argument("--worker-timeout", type=float, default=WORKER_TIMEOUT_S, metavar="S",
                   help=f"with --dask: give up when no worker has been connected for S s (default {WORKER_TIMEOUT_S:g})")
    p.add_argument("--max-trials", type=int, default=MAX_TRIALS,
                   help=f"refuse a bigger --budget before running anything, with an estimate (default {MAX_TRIALS})")
    p.add_argument("--dry-run", action="store_true", help="print the trials and a measured time estimate")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.add_argument("--out", metavar="DIR", help="write history.csv, params.json, tune.json, before_after.png")
    add_progress_flag(p)
    from .cli import _add_values_args

    _add_values_args(p)  # the setting every trial starts from: its tuned values are "before"
    p.set_defaults(func=cmd_tune)
