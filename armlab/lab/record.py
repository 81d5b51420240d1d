"""The record of the current run: a bounded numpy buffer of rows, safe to read while written."""

from __future__ import annotations

import threading

import numpy as np


class RunRecord:
    """Rows of floats under fixed column names; the oldest rows drop out past ``capacity``.

    Written by the simulation thread, read by the UI thread; every access takes the lock and
    readers get copies, so a reader never sees a half-written row.
    """

    def __init__(self, columns: list[str], capacity: int = 60_000):
        self.columns = list(columns)
        self._col = {c: i for i, c in enumerate(self.columns)}
        self._buf = np.empty((capacity, len(self.columns)))
        self._start = 0  # index of the oldest row in the ring
        self._count = 0
        self.appended = 0  # rows appended since the last clear(), those dropped out included
        self.generation = 0  # increases at every clear(): which run the rows belong to
        self._lock = threading.RLock()

    def __len__(self) -> int:
        return self._count

    @property
    def capacity(self) -> int:
        return self._buf.shape[0]

    def append(self, row: list[float]) -> None:
        with self._lock:
            cap = self.capacity
            i = (self._start + self._count) % cap
            self._buf[i] = row
            if self._count < cap:
                self._count += 1
            else:
                self._start = (self._start + 1) % cap
            self.appended += 1

    def extend(self, rows: np.ndarray) -> None:
        """Append ``rows`` (n, len(columns)) in order, as n appends would."""
        with self._lock:
            cap, total = self.capacity, len(rows)
            rows = rows[-cap:]
            n = len(rows)
            i = (self._start + self._count + np.arange(n)) % cap
            self._buf[i] = rows
            over = max(0, self._count + n - cap)
            self._count = min(cap, self._count + n)
            self._start = (self._start + over) % cap
            self.appended += total

    def newer_than(self, appended: int) -> np.ndarray:
        """A copy of the rows appended after the first ``appended`` of this run (those still
        kept), oldest first: what a mirror of this record has not seen yet."""
        with self._lock:
            return self.rows(min(self._count, max(0, self.appended - appended)))

    def clear(self, columns: list[str] | None = None) -> None:
        with self._lock:
            if columns is not None and columns != self.columns:
                self.columns = list(columns)
                self._col = {c: i for i, c in enumerate(self.columns)}
                self._buf = np.empty((self.capacity, len(self.columns)))
            self._start = 0
            self._count = 0
            self.appended = 0
            self.generation += 1

    def _order(self, last: int | None = None) -> np.ndarray:
        """Ring indices of the newest ``last`` rows (all when None), oldest first; under the lock."""
        n = self._count if last is None else min(last, self._count)
        first = (self._start + self._count - n) % self.capacity
        return (first + np.arange(n)) % self.capacity

    def rows(self, last: int | None = None) -> np.ndarray:
        """A copy of the newest ``last`` rows (all when None), oldest first."""
        with self._lock:
            return self._buf[self._order(last)]  # fancy indexing copies

    def table(self, last: int | None = None) -> tuple[list[str], np.ndarray]:
        """(columns, rows) read together, so a reset in between cannot mismatch them."""
        with self._lock:
            return list(self.columns), self.rows(last)

    def generation_table(self) -> tuple[int, list[str], np.ndarray]:
        """(generation, columns, rows) read together: a reader can tell which run it copied."""
        with self._lock:
            return self.generation, list(self.columns), self.rows()

    def since(self, column: str, value: float,
              columns: tuple[str, ...] | None = None) -> tuple[list[str], np.ndarray]:
        """(columns, rows whose ``column`` ≥ value), e.g. the rows since a step began; only the
        named ``columns`` (in that order) when given, so a reader copies no more than it uses."""
        with self._lock:
            idx = self._order()
            idx = idx[self._buf[idx, self._col[column]] >= value]
            names = list(self.columns) if columns is None else list(columns)
            return names, self._buf[np.ix_(idx, [self._col[c] for c in names])]

