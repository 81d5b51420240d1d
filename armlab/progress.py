"""One progress style for long commands (sweep, reproduce, validate, tune): done/total, rate,
time left, on stderr.

    with progress_bar(total, "sweep", enabled=args.progress, unit="trials") as advance:
        for chunk in ...:
            advance(len(chunk))

``enabled=None`` (the default) draws only when stderr is a terminal, so a piped or logged run
stays quiet; ``True`` (``--progress``) draws anyway — a rich bar on a terminal, else a plain
line every few seconds, which a log file can hold; ``False`` never draws. Nothing is written to
stdout, which belongs to the command's result (one JSON document with ``--json``).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

PLAIN_EVERY_S = 5.0  # a progress line at most this often when stderr is a file or pipe


def add_progress_flag(parser) -> None:
    """``--progress``: the flag every long command shares."""
    parser.add_argument("--progress", action="store_true", default=None,
                        help="draw progress on stderr even when it is not a terminal")


def _rate_and_left(done_now: int, total: int, elapsed_s: float) -> tuple[float, float]:
    rate = done_now / elapsed_s if elapsed_s > 0 else 0.0
    return rate, ((total - done_now) / rate if rate > 0 else math.inf)


def plain_line(label: str, done: int, total: int, rate: float, left_s: float, unit: str) -> str:
    """'sweep: 30/100 trials  12.3/s  6 s left' — the same figures the bar shows."""
    left = f"{left_s:.0f} s left" if math.isfinite(left_s) else "? s left"
    return f"{label}: {done}/{total} {unit}  {rate:.1f}/s  {left}"


@contextmanager
def progress_bar(total: int, label: str, enabled: bool | None = None, done: int = 0,
                 unit: str = "trials", stream=None) -> Iterator[Callable[[int], None]]:
    """Yields ``advance(n=1)``; ``done`` items already finished (a resumed run) start the count.

    The rate and time left count only what this run did, not the ``done`` it started with.
    """
    stream = stream if stream is not None else sys.stderr
    if enabled is None:
        enabled = bool(getattr(stream, "isatty", lambda: False)())
    if not enabled:
        yield lambda n=1: None
        return
    if getattr(stream, "isatty", lambda: False)():
        with _rich_bar(total, label, done, unit, stream) as advance:
            yield advance
        return
    with _plain_lines(total, label, done, unit, stream) as advance:
        yield advance


@contextmanager
def _rich_bar(total, label, done, unit, stream):
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn,
                               TimeRemainingColumn)
    from rich.text import Text

    class RateColumn(ProgressColumn):
        def render(self, task) -> Text:
            return Text(f"{task.speed:.1f} {unit}/s" if task.speed else f"? {unit}/s")

    # no stdout/stderr redirection: a print() during the bar keeps its own stream
    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn(unit),
                   RateColumn(), TimeRemainingColumn(), TextColumn("left"),
                   console=Console(file=stream), redirect_stdout=False, redirect_stderr=False)
    with bar:
        task = bar.add_task(label, total=total, completed=done)
        yield lambda n=1: bar.advance(task, n)


@contextmanager
def _plain_lines(total, label, done, unit, stream):
    t0 = time.perf_counter()
    state = {"done": done, "shown_at": -math.inf, "shown": None}

    def show() -> None:
        rate, left = _rate_and_left(state["done"] - done, total - done, time.perf_counter() - t0)
        stream.write(plain_line(label, state["done"], total, rate, left, unit) + "\n")
        stream.flush()
        state["shown_at"], state["shown"] = time.perf_counter(), state["done"]

    def advance(n: int = 1) -> None:
        state["done"] += n
        if time.perf_counter() - state["shown_at"] >= PLAIN_EVERY_S:
            show()

    try:
        yield advance
    finally:
        if state["shown"] != state["done"]:  # the last figures, once
            show()
