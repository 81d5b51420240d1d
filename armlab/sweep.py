"""``armlab sweep``: one trial per grid point, in chunks, on local processes or a Dask cluster.

Chunks go to any ``concurrent.futures.Executor``: a local process pool by default, or
``distributed.Client(address).get_executor()`` with ``--dask``. Rows are appended to the CSV as
chunks finish, so an interrupted sweep keeps them and ``--resume`` runs only what is missing.
A chunk whose worker dies is submitted again; a trial that raises is a row with its message;
a cluster that goes away ends the sweep within bounded time (armlab.cluster).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import sys
import time
import threading
from concurrent.futures import FIRST_COMPLETED, Executor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import params as P
from .cluster import CONNECT_TIMEOUT_S, WORKER_TIMEOUT_S, ClusterLost, dask_executor
from .lifeline import process_pool, terminate_workers
from .progress import add_progress_flag, progress_bar
from .sweep_file import METRIC_COLUMNS, RESULT_COLUMNS, plot_results, point_key, points_done, rows_in

MAX_TRIALS = 100_000  # --max-trials' default: a bigger grid is a mistake more often than not
MAX_CHUNK = 256  # arms per batch: past this the vectorised math gains nothing
MAX_RETRIES = 3
KILL_ONCE_ENV = "ARMLAB_SWEEP_KILL_ONCE"  # fault injection for tests: a marker file path
POLL_S = 0.2  # how often a running sweep looks at its cancel flag


class SweepCancelled(Exception):
    """A sweep stopped on request (its ``cancel`` event, or raised by its row callback)."""


@dataclass(frozen=True)
class Axis:
    name: str
    values: tuple[float, ...]


GRID_FORMS = "NAME=START:STOP:N, NAME=log:START:STOP:N or NAME=V1,V2,..."


def parse_grid(text: str) -> Axis:
    """A sweep axis from one of three forms, every value validated against its declaration:
    'NAME=START:STOP:N' (N evenly spaced, both ends included), 'NAME=log:START:STOP:N' (N
    log-spaced, START and STOP > 0) or 'NAME=V1,V2,...' (these values, in this order)."""
    name, sep, spec = text.partition("=")
    name, spec = name.strip(), spec.strip()
    if not sep or not name or not spec:
        raise P.ParamError(f"malformed --grid '{text}': expected {GRID_FORMS}, e.g. fepc.k_l=0:2:11")
    if ":" not in spec:
        values = [P.check_value(name, v.strip()) for v in spec.split(",")]
        if len(set(values)) != len(values):
            raise P.ParamError(f"--grid {name}: a value appears twice in '{spec}'")
        return Axis(name, tuple(values))
    parts = spec.split(":")
    log = parts[0].strip().lower() == "log"
    if log:
        parts = parts[1:]
    if len(parts) != 3:
        raise P.ParamError(f"malformed --grid '{text}': expected NAME=START:STOP:N (or {GRID_FORMS}), "
                           "e.g. fepc.k_l=0:2:11")
    start, stop = P.check_value(name, parts[0].strip()), P.check_value(name, parts[1].strip())
    try:
        n = int(parts[2])
    except ValueError:
        n = 0
    if n < 1:
        raise P.ParamError(f"--grid {name}: N must be a whole number ≥ 1, got '{parts[2]}'")
    if log and not (start > 0 and stop > 0):
        raise P.ParamError(f"--grid {name}: log spacing needs START and STOP above 0, got {start:g} and {stop:g}")
    spaced = np.geomspace(start, stop, n) if log else np.linspace(start, stop, n)
    spaced[0], spaced[-1] = start, stop  # exactly the given ends, not a rounded exp(log(x))
    # every point checked before any runs: a choice parameter takes whole numbers only
    return Axis(name, tuple(P.check_value(name, float(x)) for x in spaced))


def grid_size(axes: list[Axis]) -> int:
    return math.prod(len(a.values) for a in axes)


def grid_points(axes: list[Axis]) -> list[tuple[float, ...]]:
    return list(itertools.product(*(a.values for a in axes)))


def _row(point, metrics: dict | None, error: str = "") -> list:
    return list(point) + [None if metrics is None else metrics.get(k) for k in METRIC_COLUMNS] + [error]


def run_chunk(controller: str, duration_s: float, base: dict[str, float], names: list[str],
              points: list[tuple[float, ...]], model_path: str | None = None) -> list[list]:
    """Trials for ``points`` (values of ``names`` over ``base``); rows of point + metrics + error.

    A trial that raises is a row with no metrics and its message in ``error``: the batch is
    run again one arm at a time so that the other trials keep their results.
    """
    marker = os.environ.get(KILL_ONCE_ENV)
    if marker and not os.path.exists(marker):
        Path(marker).write_text("killed")
        os._exit(1)
    from .batch_control import run_batch  # any controller: vectorised, or per arm in the batch

    try:
        values = [P.resolve(base, dict(zip(names, p))) for p in points]
        metrics = run_batch(values, controller, duration_s, model_path)["metrics"]
        return [_row(p, m) for p, m in zip(points, metrics)]
    except Exception:
        if len(points) == 1:
            return [_row(points[0], None, _one_line(sys.exc_info()[1]))]
    rows = []
    for p in points:
        try:
            v = P.resolve(base, dict(zip(names, p)))
            rows.append(_row(p, run_batch([v], controller, duration_s, model_path)["metrics"][0]))
        except Exception as exc:
            rows.append(_row(p, None, _one_line(exc)))
    return rows


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:500]


def _lost_worker(exc: BaseException) -> bool:
    """Whether a chunk failed because its worker went away (retry), not because it raised."""
    if isinstance(exc, (BrokenProcessPool, OSError, EOFError)):
        return True
    # Dask's names, matched by name so that distributed stays an optional import
    return type(exc).__name__ in {"KilledWorker", "CommClosedError", "CancelledError", "FutureCancelledError"}


def _shutdown(executor: Executor, wait: bool) -> None:
    try:
        executor.shutdown(wait=wait, cancel_futures=True)
    except TypeError:  # Dask's ClientExecutor knows no cancel_futures
        executor.shutdown(wait=wait)


def run_sweep(controller: str, axes: list[Axis], base: dict[str, float], duration_s: float,
              out: Path, workers: int = 0, dask_address: str | None = None, resume: bool = False,
              model_path: str | None = None, chunk: int = 0, progress: bool | None = None,
              on_rows=None, cancel: threading.Event | None = None, force: bool = False,
              connect_timeout_s: float = CONNECT_TIMEOUT_S, worker_timeout_s: float = WORKER_TIMEOUT_S) -> dict:
    """Run every grid point not already in ``out`` (with ``resume``); returns a summary.

    An existing ``out`` is refused unless ``resume`` (finish it) or ``force`` (start it over).
    ``progress``: None draws a bar when stderr is a terminal, True always, False never.
    ``cancel`` set (checked every POLL_S), Ctrl-C, or an exception raised by ``on_rows`` ends
    the sweep and kills the local workers at once instead of waiting for their chunks; the
    first raises :class:`SweepCancelled`. With ``dask_address``, a cluster that goes away
    raises :class:`ClusterLost` (see armlab.cluster) within the timeouts.
    """
    names = [a.name for a in axes]
    header = names + RESULT_COLUMNS
    points = grid_points(axes)
    setup = {"controller": controller, "duration_s": duration_s, "model": model_path,
             "grid": {a.name: list(a.values) for a in axes}, "base": base}
    setup_path = out.with_name(out.name + ".setup.json")  # what the rows in ``out`` were run with
    done, repaired = set(), 0
    if out.exists() and not (resume or force):
        raise P.ParamError(f"--out {out} exists: --resume finishes that sweep, --force starts it over")
    if resume and out.exists():
        before = json.loads(setup_path.read_text()) if setup_path.exists() else None
        if before != json.loads(json.dumps(setup)):
            differs = sorted(k for k in setup if before is None or before.get(k) != json.loads(json.dumps(setup[k])))
            raise P.ParamError(f"--resume: {out} was run with another setup ({', '.join(differs)} differ"
                               f"{'; no ' + setup_path.name if before is None else ''}); start a new --out")
        done, repaired = points_done(out, header, names)
    todo = [p for p in points if point_key(p) not in done]
    cluster = ExitStack()  # the Dask client, closed when the sweep ends
    watch = None
    if dask_address:
        dask = cluster.enter_context(dask_executor(dask_address, connect_timeout_s, worker_timeout_s))
        watch, workers = dask.watch, dask.threads  # chunks sized by the cluster, not by this machine

        def make_executor():
            return dask.executor
    else:
        workers = workers or os.cpu_count() or 1

        def make_executor():
            return process_pool(workers)
    size = chunk or max(1, min(MAX_CHUNK, math.ceil(len(todo) / (workers * 4)) if todo else 1))
    chunks = [todo[i:i + size] for i in range(0, len(todo), size)]
    fresh = not (resume and out.exists())
    fh = open(out, "w" if fresh else "a", newline="")
    writer = csv.writer(fh)
    if fresh:
        writer.writerow(header)
        fh.flush()
        setup_path.write_text(json.dumps(setup, indent=1))
    t0 = time.perf_counter()
    retries = {i: 0 for i in range(len(chunks))}
    pending = set(range(len(chunks)))
    failed = 0
    executor = make_executor()
    ok = False
    try:
        with progress_bar(len(points), "sweep", progress, done=len(points) - len(todo)) as advance:
            while pending:
                futures = {executor.submit(run_chunk, controller, duration_s, base, names, chunks[i],
                                           model_path): i for i in sorted(pending)}
                broken = False
                waiting = set(futures)
                while waiting:
                    finished, waiting = wait(waiting, timeout=POLL_S, return_when=FIRST_COMPLETED)
                    if cancel is not None and cancel.is_set():
                        raise SweepCancelled
                    if watch is not None:
                        watch.check()
                    for fut in finished:
                        i = futures[fut]
                        try:
                            rows = fut.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        except BaseException as exc:
                            if watch is not None and not watch.scheduler_up():
                                watch.check(force=True)  # raises once the scheduler stays away; if it came
                                # back, the outer loop resubmits what is missing
                                continue
                            if not _lost_worker(exc):  # the chunk itself failed: again would fail again
                                raise
                            retries[i] += 1
                            if retries[i] > MAX_RETRIES:
                                raise RuntimeError(f"chunk {i} lost its worker {retries[i]} times: {exc}") from exc
                            continue
                        writer.writerows(rows)
                        fh.flush()
                        pending.discard(i)
                        failed += sum(1 for r in rows if r[-1])
                        if on_rows:
                            on_rows(rows)
                        advance(len(rows))
                if broken and watch is None:  # a local worker died: its pool is gone; the lost chunks run again
                    for i in pending:
                        retries[i] += 1
                        if retries[i] > MAX_RETRIES:
                            raise RuntimeError(f"chunk {i} lost its worker {retries[i]} times")
                    _shutdown(executor, wait=False)
                    executor = make_executor()
        ok = True
    except BaseException:
        if watch is None:  # don't let a cancelled or interrupted sweep wait for running chunks
            terminate_workers(executor)
        raise
    finally:
        _shutdown(executor, wait=ok)  # after a failure, waiting could be forever (a dead scheduler)
        fh.close()
        cluster.close()
    lost = sorted(watch.lost) if watch else []
    return {"trials": len(points), "ran": len(todo), "skipped": len(points) - len(todo),
            "failed": failed, "repaired_rows": repaired, "wall_s": time.perf_counter() - t0,
            "retries": sum(retries.values()) + (watch.rerun if watch else 0), "lost_workers": lost,
            "workers": workers, "out": str(out)}


def estimate(controller: str, axes: list[Axis], base: dict[str, float], duration_s: float,
             model_path: str | None = None, sample: int = 16, sample_s: float = 0.2) -> float:
    """Wall seconds per trial on one worker, measured: a batch of up to ``sample`` of the grid's
    points for ``sample_s`` simulated seconds, scaled to ``duration_s``."""
    names = [a.name for a in axes]
    points = list(itertools.islice(itertools.product(*(a.values for a in axes)), sample))
    sim_s = min(duration_s, sample_s)
    t0 = time.perf_counter()
    run_chunk(controller, sim_s, base, names, points, model_path)
    return (time.perf_counter() - t0) / len(points) * duration_s / sim_s


def duration_text(seconds: float) -> str:
    """'40 s', '12 min', '3.5 h', '2.1 days'."""
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= 2 * size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.0f} s"


def cmd_sweep(args) -> int:
    from .cli import resolve_values
    from .controllers import CONTROLLERS

    if args.controller not in CONTROLLERS:
        raise P.ParamError(f"unknown controller '{args.controller}'; choose from {', '.join(CONTROLLERS)}")
    if not args.grid:
        raise P.ParamError(f"give at least one --grid: {GRID_FORMS}")
    axes = [parse_grid(g) for g in args.grid]
    if len({a.name for a in axes}) != len(axes):
        raise P.ParamError("each --grid parameter may appear once")
    if args.plot and args.plot not in METRIC_COLUMNS:
        raise P.ParamError(f"--plot: unknown metric '{args.plot}'; choose from {', '.join(METRIC_COLUMNS)}")
    if args.plot and len(axes) > 2:
        raise P.ParamError("--plot needs a grid of one or two parameters")
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise P.ParamError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.workers < 0:
        raise P.ParamError(f"--workers must be 0 (the core count) or more, got {args.workers}")
    for flag, v in (("--connect-timeout", args.connect_timeout), ("--worker-timeout", args.worker_timeout)):
        if not (v > 0 and math.isfinite(v)):
            raise P.ParamError(f"{flag} must be a positive number of seconds, got {v}")
    base = resolve_values(args)
    out = Path(args.out)
    if not out.parent.is_dir():
        raise P.ParamError(f"--out {out}: folder {out.parent} does not exist")
    n = grid_size(axes)
    if args.dry_run or n > args.max_trials:  # measured, so the user can judge what they asked for
        workers = args.workers or os.cpu_count() or 1
        per_trial = estimate(args.controller, axes, base, args.duration, args.model)
        where = "per worker thread of the cluster" if args.dask else f"on {workers} local workers"
        total = per_trial * n / (1 if args.dask else workers)
        guess = f"about {duration_text(total)} {where} ({per_trial:.3g} s per {args.duration:g} s trial, measured)"
        over = n > args.max_trials
        if over and not args.dry_run:
            raise P.ParamError(f"{n} trials is more than --max-trials {args.max_trials}: {guess}; "
                               "coarsen the grid or raise --max-trials")
        print(f"{n} trials: {guess}" + (f"; more than --max-trials {args.max_trials}" if over else ""))
        return 0
    try:
        summary = run_sweep(args.controller, axes, base, args.duration, out, workers=args.workers,
                            dask_address=args.dask, resume=args.resume, model_path=args.model,
                            progress=args.progress, force=args.force,
                            connect_timeout_s=args.connect_timeout, worker_timeout_s=args.worker_timeout)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the rows finished so far are in {out}; rerun with --resume", file=sys.stderr)
        return 130
    except ClusterLost as exc:
        have = rows_in(out)
        print(f"armlab: sweep stopped: {exc}; {have} of {n} trials are in {out}: run the same command "
              "with --resume to finish it", file=sys.stderr)
        return 1
    if summary["repaired_rows"]:
        print(f"--resume: dropped {summary['repaired_rows']} cut row(s) from {out}; their points ran again",
              file=sys.stderr)
    lost = summary["lost_workers"]
    on = f"{summary['workers']} {'Dask worker threads' if args.dask else 'local workers'}"
    failed = f" ({summary['failed']} failed: see the error column)" if summary["failed"] else ""
    print(f"{summary['ran']} trials run on {on}{failed}, "
          f"{summary['skipped']} already in {out}, {summary['wall_s']:.1f} s wall, "
          f"{summary['retries']} chunks run again, {len(lost)} workers lost"
          + (f" ({', '.join(lost)})" if lost else ""))
    if args.plot:
        png = plot_results(out, axes, args.plot, out.with_suffix(f".{args.plot}.png"))
        print(f"plot: {png}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("sweep", help="run a trial at every point of a parameter grid")
    p.add_argument("--controller", required=True)
    p.add_argument("--grid", action="append", default=[], metavar="NAME=START:STOP:N",
                   help=f"an axis of the grid (repeatable): {GRID_FORMS}")
    p.add_argument("--preset")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--model")
    p.add_argument("--duration", type=float, required=True, help="simulated seconds per trial")
    p.add_argument("--out", required=True, help="results CSV (appended to with --resume)")
    p.add_argument("--workers", type=int, default=0, help="local processes (default: core count)")
    p.add_argument("--dask", metavar="ADDRESS", help="run chunks on this Dask scheduler instead")
    p.add_argument("--resume", action="store_true", help="run only the points missing from --out")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument("--max-trials", type=int, default=MAX_TRIALS,
                   help=f"refuse a bigger grid before running anything (default {MAX_TRIALS})")
    p.add_argument("--dry-run", action="store_true", help="print the trial count and a measured time estimate")
    p.add_argument("--connect-timeout", type=float, default=CONNECT_TIMEOUT_S, metavar="S",
                   help=f"with --dask: give up on a scheduler that does not answer for S s (default {CONNECT_TIMEOUT_S:g})")
    p.add_argument("--worker-timeout", type=float, default=WORKER_TIMEOUT_S, metavar="S",
                   help=f"with --dask: give up when no worker has been connected for S s (default {WORKER_TIMEOUT_S:g})")
    p.add_argument("--plot", metavar="METRIC", help=f"heat map / curve PNG of one of: {', '.join(METRIC_COLUMNS)}")
    add_progress_flag(p)
    p.set_defaults(func=cmd_sweep)
