"""``armlab sweep``: one trial per grid point, in chunks, on local processes or a Dask cluster.

Chunks go to any ``concurrent.futures.Executor``: a local process pool by default, or
``distributed.Client(address).get_executor()`` with ``--dask``. Rows are appended to the CSV as
chunks finish, so an interrupted sweep keeps them and ``--resume`` runs only what is missing.
A chunk whose worker dies is submitted again.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import sys
import time
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
import multiprocessing

import numpy as np

from . import params as P
from .metrics import KEYS

METRIC_COLUMNS = list(KEYS) + ["diverged"]
MAX_CHUNK = 256  # arms per batch: past this the vectorised math gains nothing
MAX_RETRIES = 3
KILL_ONCE_ENV = "ARMLAB_SWEEP_KILL_ONCE"  # fault injection for tests: a marker file path


@dataclass(frozen=True)
class Axis:
    name: str
    values: tuple[float, ...]


def parse_grid(text: str) -> Axis:
    """'NAME=START:STOP:N' → N evenly spaced values from START to STOP, all validated."""
    name, sep, spec = text.partition("=")
    parts = spec.split(":")
    if not sep or len(parts) != 3:
        raise P.ParamError(f"malformed --grid '{text}': expected NAME=START:STOP:N, e.g. fepc.k_l=0:2:11")
    name = name.strip()
    start, stop = P.check_value(name, parts[0]), P.check_value(name, parts[1])
    try:
        n = int(parts[2])
    except ValueError:
        n = 0
    if n < 1:
        raise P.ParamError(f"--grid {name}: N must be a whole number ≥ 1, got '{parts[2]}'")
    # every point checked before any runs: a choice parameter takes whole numbers only
    return Axis(name, tuple(P.check_value(name, float(x)) for x in np.linspace(start, stop, n)))


def grid_points(axes: list[Axis]) -> list[tuple[float, ...]]:
    return list(itertools.product(*(a.values for a in axes)))


def point_key(point) -> tuple[str, ...]:
    return tuple(repr(float(x)) for x in point)


def run_chunk(controller: str, duration_s: float, base: dict[str, float], names: list[str],
              points: list[tuple[float, ...]], model_path: str | None = None) -> list[list]:
    """Trials for ``points`` (values of ``names`` over ``base``); rows of point + metrics."""
    marker = os.environ.get(KILL_ONCE_ENV)
    if marker and not os.path.exists(marker):
        Path(marker).write_text("killed")
        os._exit(1)
    from .batch_control import run_batch  # any controller: vectorised, or per arm in the batch

    values = [P.resolve(base, dict(zip(names, p))) for p in points]
    metrics = run_batch(values, controller, duration_s, model_path)["metrics"]
    return [list(p) + [m.get(k) for k in METRIC_COLUMNS] for p, m in zip(points, metrics)]


class Progress:
    """One self-overwriting line on stderr: done/total, rate, time left."""

    def __init__(self, total: int, already: int = 0, stream=sys.stderr):
        self.total, self.done, self.start_done = total, already, already
        self.t0 = time.perf_counter()
        self.stream = stream

    def advance(self, n: int) -> None:
        self.done += n
        elapsed = time.perf_counter() - self.t0
        rate = (self.done - self.start_done) / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        width = 30
        filled = int(width * self.done / max(1, self.total))
        eta = f"{left:5.0f} s left" if math.isfinite(left) else "   ? s left"
        self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} trials"
                          f"  {rate:6.1f}/s  {eta}")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def _local_executor(workers: int) -> Executor:
    # spawn, not fork: the lab calls this from a process that runs threads
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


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
              model_path: str | None = None, chunk: int = 0, progress: bool = True,
              on_rows=None) -> dict:
    """Run every grid point not already in ``out`` (with ``resume``); returns a summary."""
    names = [a.name for a in axes]
    header = names + METRIC_COLUMNS
    points = grid_points(axes)
    done: set[tuple[str, ...]] = set()
    setup = {"controller": controller, "duration_s": duration_s, "model": model_path,
             "grid": {a.name: list(a.values) for a in axes}, "base": base}
    setup_path = out.with_name(out.name + ".setup.json")  # what the rows in ``out`` were run with
    if resume and out.exists():
        with open(out, newline="") as fh:
            rows = list(csv.reader(fh))
        if rows and rows[0] != header:
            raise P.ParamError(f"--resume: {out} has columns {rows[0][:len(names)]}, this sweep {names}")
        before = json.loads(setup_path.read_text()) if setup_path.exists() else None
        if before != json.loads(json.dumps(setup)):
            differs = sorted(k for k in setup if before is None or before.get(k) != json.loads(json.dumps(setup[k])))
            raise P.ParamError(f"--resume: {out} was run with another setup ({', '.join(differs)} differ"
                               f"{'; no ' + setup_path.name if before is None else ''}); start a new --out")
        done = {tuple(repr(float(x)) for x in r[: len(names)]) for r in rows[1:] if r}
    todo = [p for p in points if point_key(p) not in done]
    workers = workers or os.cpu_count() or 1
    size = chunk or max(1, min(MAX_CHUNK, math.ceil(len(todo) / (workers * 4)) if todo else 1))
    chunks = [todo[i:i + size] for i in range(0, len(todo), size)]
    bar = Progress(len(points), len(points) - len(todo)) if progress else None
    fresh = not (resume and out.exists())
    fh = open(out, "w" if fresh else "a", newline="")
    writer = csv.writer(fh)
    if fresh:
        writer.writerow(header)
        setup_path.write_text(json.dumps(setup, indent=1))
    client = None
    if dask_address:
        from distributed import Client  # optional extra: armlab[cluster]

        client = Client(dask_address)
        make_executor = client.get_executor
    else:
        def make_executor():
            return _local_executor(workers)
    t0 = time.perf_counter()
    retries = {i: 0 for i in range(len(chunks))}
    pending = set(range(len(chunks)))
    executor = make_executor()
    try:
        while pending:
            futures = {executor.submit(run_chunk, controller, duration_s, base, names, chunks[i],
                                       model_path): i for i in sorted(pending)}
            broken = False
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    rows = fut.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                except Exception as exc:
                    if not _lost_worker(exc):  # the chunk itself failed: again would fail again
                        raise
                    retries[i] += 1
                    if retries[i] > MAX_RETRIES:
                        raise RuntimeError(f"chunk {i} lost its worker {retries[i]} times: {exc}") from exc
                    continue
                writer.writerows(rows)
                fh.flush()
                pending.discard(i)
                if on_rows:
                    on_rows(rows)
                if bar:
                    bar.advance(len(rows))
            if broken:  # a local worker died: its pool is gone; the lost chunks run again
                for i in pending:
                    retries[i] += 1
                    if retries[i] > MAX_RETRIES:
                        raise RuntimeError(f"chunk {i} lost its worker {retries[i]} times")
                _shutdown(executor, wait=False)
                executor = make_executor()
    finally:
        if bar:
            bar.close()
        _shutdown(executor, wait=True)
        fh.close()
        if client is not None:
            client.close()
    return {"trials": len(points), "ran": len(todo), "skipped": len(points) - len(todo),
            "wall_s": time.perf_counter() - t0, "retries": sum(retries.values()), "out": str(out)}


def read_results(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and a float array (None → nan, True/False → 1/0) of a sweep CSV."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))

    words = {"": math.nan, "None": math.nan, "True": 1.0, "False": 0.0}

    def num(x: str) -> float:
        return words[x] if x in words else float(x)

    return rows[0], np.array([[num(x) for x in r] for r in rows[1:]], dtype=float).reshape(-1, len(rows[0]))


def draw_results(axes: list[Axis], header: list[str], data: np.ndarray, metric: str):
    """A matplotlib Figure: heat map of ``metric`` over two parameters, a curve over one."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if metric not in header:
        raise P.ParamError(f"--plot: unknown metric '{metric}'; choose from {', '.join(METRIC_COLUMNS)}")
    col = header.index(metric)
    fig = Figure(figsize=(6.4, 4.8), dpi=110)
    FigureCanvasAgg(fig)  # no pyplot: safe from the lab's threads
    ax = fig.add_subplot()
    if len(axes) == 1:
        order = np.argsort(data[:, 0])
        ax.plot(data[order, 0], data[order, col], "o-")
        ax.set_xlabel(axes[0].name)
        ax.set_ylabel(metric)
    else:
        xs, ys = np.array(axes[0].values), np.array(axes[1].values)
        grid = np.full((len(ys), len(xs)), np.nan)
        for row in data:
            i = int(np.argmin(np.abs(ys - row[1])))
            j = int(np.argmin(np.abs(xs - row[0])))
            grid[i, j] = row[col]
        mesh = ax.pcolormesh(xs, ys, np.ma.masked_invalid(grid), shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=f"{metric} (blank: none)")
        ax.set_xlabel(axes[0].name)
        ax.set_ylabel(axes[1].name)
    ax.set_title(f"{metric} over the sweep")
    fig.tight_layout()
    return fig


def plot_results(path: Path, axes: list[Axis], metric: str, png: Path) -> Path:
    """Heat map (or curve) of ``metric`` from a sweep CSV, saved as PNG."""
    header, data = read_results(path)
    draw_results(axes, header, data, metric).savefig(png)
    return png


def cmd_sweep(args) -> int:
    from .cli import resolve_values
    from .controllers import CONTROLLERS

    if args.controller not in CONTROLLERS:
        raise P.ParamError(f"unknown controller '{args.controller}'; choose from {', '.join(CONTROLLERS)}")
    if not args.grid:
        raise P.ParamError("give at least one --grid NAME=START:STOP:N")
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
    base = resolve_values(args)
    out = Path(args.out)
    if not out.parent.is_dir():
        raise P.ParamError(f"--out {out}: folder {out.parent} does not exist")
    try:
        summary = run_sweep(args.controller, axes, base, args.duration, out, workers=args.workers,
                            dask_address=args.dask, resume=args.resume, model_path=args.model)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the rows finished so far are in {out}; rerun with --resume", file=sys.stderr)
        return 130
    print(f"{summary['ran']} trials run, {summary['skipped']} already in {out}, "
          f"{summary['wall_s']:.1f} s wall, {summary['retries']} retried chunks")
    if args.plot:
        png = plot_results(out, axes, args.plot, out.with_suffix(f".{args.plot}.png"))
        print(f"plot: {png}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("sweep", help="run a trial at every point of a parameter grid")
    p.add_argument("--controller", required=True)
    p.add_argument("--grid", action="append", default=[], metavar="NAME=START:STOP:N")
    p.add_argument("--preset")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--model")
    p.add_argument("--duration", type=float, required=True, help="simulated seconds per trial")
    p.add_argument("--out", required=True, help="results CSV (appended to with --resume)")
    p.add_argument("--workers", type=int, default=0, help="local processes (default: core count)")
    p.add_argument("--dask", metavar="ADDRESS", help="run chunks on this Dask scheduler instead")
    p.add_argument("--resume", action="store_true", help="run only the points missing from --out")
    p.add_argument("--plot", metavar="METRIC", help=f"heat map / curve PNG of one of: {', '.join(METRIC_COLUMNS)}")
    p.set_defaults(func=cmd_sweep)
