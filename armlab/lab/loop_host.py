"""Sandbox arms in a process of their own: the lab's process draws pages, the loop process simulates.

One Python process runs on about one core, whatever the machine has: its interpreter lock lets
one thread at a time run Python. Forty sandbox arms need about 0.6 of a core for their physics
and their pages about as much again for drawing (``armlab bench --clients 40 --mode sandbox``),
so in one process neither kept up. The :class:`LoopHost` starts the loop process, where one
:class:`~armlab.lab.loop.LoopGroup` steps every session's :class:`~armlab.lab.loop.LabLoop`
exactly as the lab process would; here each session holds a :class:`RemoteLoop`, the loop's
stand-in with the same commands and reads. A command is checked here (a bad value is refused at
once, with the reason) and sent down the pipe; every ``PUBLISH_S`` the loop process sends what
changed — each loop's status, the record rows added, its events — and the host's reader thread
mirrors them, so reads never wait on the other process.

The science is untouched: the loop process runs the same ``LabLoop`` code, so an arm steps to
the same bits as in the lab process (tests/test_lab_loop_host.py checks it row by row).
"""

from __future__ import annotations

import itertools
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path

from .. import params as P
from .loop import (LabEvent, LabStatus, LabLoop, LoopGroup, LoopReader, _new_status, check_controller,
                   check_drag, check_program, check_pulse, check_setting, check_speed, check_trial)
from .memory import release_freed_memory
from .record import RunRecord

PUBLISH_S = 0.02  # the loop process sends what changed 50 times a second: the pump draws at 20 Hz
PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])  # where this armlab is imported from
START_TIMEOUT_S = 60.0
TRIM_AFTER_S = 1.0  # the loop process hands freed memory back this long after an arm left  # a new loop: the process's start (imports) and the controller's reset
# the status fields sent on every change; values and program only when they are new objects
_FIELDS = tuple(f for f in LabStatus.__dataclass_fields__ if f not in ("values", "program"))
_COMMANDS = frozenset({"set_param", "set_params", "set_controller", "play", "pause", "step", "reset",
                       "set_speed", "run_trial", "pulse", "drag", "set_program"})


class LoopProcessLost(RuntimeError):
    """The loop process ended; the arms it ran are gone (a new tab starts a new process)."""


# --- the lab process's side ----------------------------------------------------------------------
class RemoteLoop(LoopReader):
    """A :class:`LabLoop` running in the loop process, seen from the lab process.

    Commands have the LabLoop's names and checks; reads (``status()``, ``record``, metrics,
    ``current_run()``) are of the mirror the host keeps current, at most ``PUBLISH_S`` old.
    """

    def __init__(self, host: "LoopHost", lid: int, model_path, dt: float, record_every: int,
                 columns: list[str], capacity: int):
        self._host, self._lid = host, lid
        self.model_path, self.dt, self.record_every = model_path, dt, record_every
        self.record = RunRecord(columns, capacity)
        self._events: queue.Queue[LabEvent] = queue.Queue()
        self._step = self._push = None
        self._status: LabStatus | None = None
        self._stopped = False
        self._lost = False

    # --- commands (any thread) ---------------------------------------------------------------------
    def _call(self, method: str, *args) -> None:
        if self._lost:
            raise P.ParamError("this arm's simulation has stopped; reload the page for a new one")
        self._host.send(("call", self._lid, method, args))

    def set_param(self, name: str, value: object) -> float:
        v = P.check_value(name, value)
        self._call("set_param", name, v)
        return v

    def set_params(self, values: dict[str, object], controller: str | None = None) -> None:
        self._call("set_params", check_setting(values, controller), controller)

    def set_controller(self, name: str) -> None:
        self._call("set_controller", check_controller(name))

    def play(self) -> None:
        self._call("play")

    def pause(self) -> None:
        self._call("pause")

    def step(self, n: int = 1) -> None:
        self._call("step", int(n))

    def reset(self) -> None:
        self._call("reset")

    def set_speed(self, speed: float) -> None:
        self._call("set_speed", check_speed(speed))

    def run_trial(self, duration_s: float) -> None:
        self._call("run_trial", check_trial(duration_s))

    def pulse(self, torque_nm: float, duration_s: float) -> None:
        self._call("pulse", *check_pulse(torque_nm, duration_s))

    def drag(self, angle_rad: float | None) -> None:
        self._call("drag", check_drag(angle_rad))

    def set_program(self, kind: str, other_deg: float = 30.0, period_s: float = 4.0) -> None:
        check_program(kind, other_deg, period_s)
        self._call("set_program", kind, float(other_deg), float(period_s))

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every command sent so far has been applied and its status mirrored here."""
        if self._lost or self._stopped:
            return False
        return self._host.request(("flush", self._lid), timeout) is not None

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self, group=None) -> "RemoteLoop":
        return self  # the host started it in the loop process

    def stop(self, timeout: float = 5.0) -> None:
        if not self._stopped:
            self._stopped = True
            self._host.forget(self._lid)

    @property
    def alive(self) -> bool:
        return not (self._stopped or self._lost) and self._host.alive

    # --- the host's reader thread ---------------------------------------------------------------------
    def _receive(self, item: tuple) -> None:
        _, fields, values, program, generation, columns, rows, events, step, push = item
        record = self.record
        with record._lock:  # a reader sees the new rows with the new generation, never half
            if columns is not None:
                record.clear(columns)
                record.generation = generation
            if rows is not None:
                record.extend(rows)
        if step is not None:
            self._step = step
        self._push = push
        for ev in events:
            self._events.put(ev)
        old = self._status
        self._status = _new_status(**dict(zip(_FIELDS, fields)),
                                   values=old.values if values is None else values,
                                   program=old.program if program is None else program)

    def _end(self, message: str) -> None:
        """The loop process is gone: say so once, and show the arm paused where it was."""
        if self._lost or self._status is None:
            return
        self._lost = True
        s = self._status
        self._status = _new_status(**{**s.__dict__, "playing": False, "trial_running": False,
                                      "paused_reason": message, "version": s.version + 1})
        self._events.put(LabEvent("error", "The simulation stopped", message + " — reload the page for a new arm."))


class LoopHost:
    """The loop process and the mirrors of its loops. ``new_loop()`` per tab; ``stop()`` at the end.

    Takes the place of a :class:`LoopGroup` in the lab (``len()``, ``alive``, ``stop()``).
    """

    def __init__(self, tick_s: float = 0.005):
        self.tick_s = tick_s
        self._loops: dict[int, RemoteLoop] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._replies: dict[int, list] = {}  # request id → [event, reply, adopt]
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()  # messages for the writer thread
        self._broken = False
        self._proc = None
        self._conn = None
        self._started = threading.Lock()  # one start at a time
        self._stopping = False
        self._start_process()

    def _start_process(self) -> None:
        # A new interpreter running this module, not multiprocessing's spawn: spawn imports the
        # caller's __main__ again, which an unguarded script (a notebook cell, a bench) would run
        # twice; nor fork, which would copy viser's threads' locks mid-use.
        ours, theirs = socket.socketpair()
        # the same armlab as this process's (a checkout, a base tree on PYTHONPATH), and the same
        # working directory: a relative model path means what it meant here
        path = os.pathsep.join(p for p in (PACKAGE_PARENT, os.environ.get("PYTHONPATH", "")) if p)
        proc = subprocess.Popen([sys.executable, "-m", "armlab.lab.loop_host", str(theirs.fileno()), repr(self.tick_s)],
                                pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL,
                                env={**os.environ, "PYTHONPATH": path})
        theirs.close()
        conn = Connection(ours.detach())
        self._conn, self._proc, self._broken = conn, proc, False
        self._outbox = queue.SimpleQueue()
        self._threads = [threading.Thread(target=self._read, args=(conn, proc), name="armlab-loop-host", daemon=True),
                         threading.Thread(target=self._write, args=(conn, self._outbox), name="armlab-loop-send",
                                          daemon=True)]
        for t in self._threads:
            t.start()

    def __len__(self) -> int:
        return len(self._loops)

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None and not self._broken

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def new_loop(self, values: dict | None = None, controller: str = "constant",
                 model_path: str | Path | None = None, tick_s: float | None = None) -> RemoteLoop:
        """A LabLoop made and started in the loop process (a new process if the last one ended);
        raises what making it raised there (a bad value: ParamError)."""
        with self._started:
            if not self.alive and not self._stopping:
                self._start_process()
        lid = next(self._ids)

        def adopt(reply):  # on the reader thread, before the batch's items: none is missed
            ok, payload = reply
            if not ok:
                return reply
            dt, record_every, columns, capacity, first = payload
            loop = RemoteLoop(self, lid, model_path, dt, record_every, columns, capacity)
            loop._status = _new_status(**dict(zip(_FIELDS, first[1])), values=first[2], program=first[3])
            loop._receive(first)
            with self._lock:
                self._loops[lid] = loop
            return True, loop

        reply = self.request(("new", lid, values, controller,
                              None if model_path is None else str(model_path), tick_s or self.tick_s),
                             START_TIMEOUT_S, adopt)
        if reply is None:
            self.forget(lid)  # made there after all, later: not left running unseen
            raise LoopProcessLost("the loop process did not answer")
        ok, payload = reply
        if not ok:
            kind, message = payload
            raise (P.ParamError if kind == "ParamError" else RuntimeError)(message)
        return payload

    def forget(self, lid: int) -> None:
        """Stop loop ``lid`` there and stop mirroring it here."""
        with self._lock:
            self._loops.pop(lid, None)
        try:
            self.send(("stop", lid))
        except P.ParamError:
            pass  # the process is gone, and the loop with it

    def send(self, message: tuple) -> None:
        """Queue ``message`` for the loop process (the writer thread sends what queued together)."""
        if self._broken:
            raise P.ParamError("the simulation process has stopped")
        self._outbox.put(message)

    def _write(self, conn, outbox: queue.SimpleQueue) -> None:
        """The host's writer thread: a GUI callback only queues, so it never waits on the pipe
        (nor for the interpreter lock after a write); a slider storm goes as a few batches."""
        while True:
            batch = [outbox.get()]
            while not outbox.empty():
                batch.append(outbox.get_nowait())
            last = None in batch
            batch = [m for m in batch if m is not None]
            try:
                if batch:
                    conn.send(batch)
            except (OSError, ValueError):
                self._broken = True
                return
            if last:
                return

    def request(self, message: tuple, timeout: float, adopt=None):
        """Send ``message`` with a request id; its reply (made by ``adopt(reply)`` on the reader
        thread when given), or None (no reply within ``timeout``)."""
        rid = next(self._ids)
        waiter = self._replies[rid] = [threading.Event(), None, adopt]
        try:
            self.send((message[0], rid) + message[1:])
            waiter[0].wait(timeout)
            return waiter[1]
        except P.ParamError:
            return None
        finally:
            self._replies.pop(rid, None)

    def stop(self, timeout: float = 5.0) -> None:
        self._stopping = True
        self._outbox.put(("quit",))
        self._outbox.put(None)  # and the writer thread ends
        if self._proc is not None:
            try:
                self._proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout)
        for t in self._threads:
            t.join(timeout)

    def _read(self, conn, proc) -> None:
        """The host's reader thread: mirror every batch; when the process ends, tell its loops."""
        while True:
            try:
                kind, items, replies = conn.recv()
            except (EOFError, OSError):
                break
            waiters = []
            for rid, reply in replies:
                waiter = self._replies.get(rid)
                if waiter is not None:
                    waiter[1] = reply if waiter[2] is None else waiter[2](reply)
                    waiters.append(waiter)
            for item in items:
                loop = self._loops.get(item[0])
                if loop is not None:
                    loop._receive(item)
            for waiter in waiters:  # after the items: a flushed status is mirrored first
                waiter[0].set()
        self._broken = True
        self._outbox.put(None)
        try:
            code = proc.wait(2.0)
        except subprocess.TimeoutExpired:  # the pipe broke but the process lives on: end it
            proc.kill()
            code = proc.wait(5.0)
        if self._stopping:
            return
        message = f"the simulation process ended (exit code {code})"
        print(f"armlab lab: {message}", file=sys.stderr)
        with self._lock:
            lost = [lp for lid, lp in self._loops.items()]
            self._loops.clear()
        for loop in lost:
            loop._end(message)
        for waiter in list(self._replies.values()):
            waiter[0].set()


# --- the loop process -------------------------------------------------------------------------------
class _Seen:
    """What the lab process has been sent of one loop."""

    __slots__ = ("version", "generation", "appended", "values", "program", "step")

    def __init__(self):
        self.version = self.generation = self.appended = -1
        self.values = self.program = self.step = None


def _changes(lid: int, loop: LabLoop, seen: _Seen, force: bool = False) -> tuple | None:
    """What changed in ``loop`` since ``seen`` (updated to now), as one wire item; None: nothing."""
    status = loop._status
    record = loop.record
    with record._lock:
        columns = rows = None
        if record.generation != seen.generation:
            columns, rows = list(record.columns), record.rows()
        elif record.appended != seen.appended:
            rows = record.newer_than(seen.appended)
        seen.generation, seen.appended = record.generation, record.appended
    events = loop.pop_events()
    if not force and status.version == seen.version and rows is None and not events:
        return None
    seen.version = status.version
    values = status.values if (force or status.values is not seen.values) else None
    program = status.program if (force or status.program is not seen.program) else None
    seen.values, seen.program = status.values, status.program
    step = loop._step if (force or loop._step is not seen.step) else None
    seen.step = loop._step
    fields = tuple(status.__dict__[f] for f in _FIELDS)
    return (lid, fields, values, program, record.generation, columns, rows, events, step, loop._push)


def serve_loops(conn, tick_s: float) -> None:
    """The loop process's main: make, command and step loops as the lab process asks; publish.

    One thread does it all, in turn — read every command waiting, step every loop once, send
    what changed — so no thread here waits for the interpreter lock: a command thread would
    wait up to a switch interval (5 ms) behind the stepping for each message it reads.
    """
    group = LoopGroup(tick_s, thread=False)
    loops: dict[int, LabLoop] = {}
    seen: dict[int, _Seen] = {}
    replies: list[tuple[int, object]] = []
    next_publish = time.perf_counter()
    trim_at = None  # when to hand closed loops' memory back (once the leaving is over)

    def handle(message: tuple) -> bool:
        """Apply one message from the lab process; False: it asks the process to end."""
        nonlocal trim_at
        kind = message[0]
        if kind == "call":
            _, lid, method, args = message
            loop = loops.get(lid)
            if loop is not None and method in _COMMANDS:
                try:
                    getattr(loop, method)(*args)
                except P.ParamError as exc:  # checked in the lab process already: told all the same
                    loop._events.put(LabEvent("warning", "Not applied", str(exc)))
        elif kind == "flush":
            _, rid, lid = message
            loop = loops.get(lid)
            if loop is None:
                replies.append((rid, None))
            else:  # answered once the loop has applied what came before, and published
                loop._send(lambda: (loop._publish(), replies.append((rid, True))))
        elif kind == "new":
            _, rid, lid, values, controller, model_path, loop_tick = message
            try:
                loop = LabLoop(values, controller, model_path, tick_s=loop_tick)
            except Exception as exc:
                name = "ParamError" if isinstance(exc, P.ParamError) else type(exc).__name__
                replies.append((rid, (False, (name, str(exc) if name == "ParamError" else f"{name}: {exc}"))))
                return True
            loops[lid], seen[lid] = loop, _Seen()
            first = _changes(lid, loop, seen[lid], force=True)
            replies.append((rid, (True, (loop.dt, loop.record_every, list(loop.record.columns),
                                         loop.record.capacity, first))))
            loop.start(group)
        elif kind == "stop":
            loop = loops.pop(message[1], None)
            seen.pop(message[1], None)
            if loop is not None:
                loop.stop()
                trim_at = time.perf_counter() + TRIM_AFTER_S
        elif kind == "quit":
            return False
        return True

    running = True
    while running:
        try:
            while running and conn.poll(0):
                for message in conn.recv():
                    running = running and handle(message)
        except (EOFError, OSError):  # the lab process is gone
            break
        busy = group.turn()
        now = time.perf_counter()
        if replies or now >= next_publish:
            next_publish = now + PUBLISH_S
            answered, replies[:] = list(replies), []
            items = [it for lid, lp in loops.items() if (it := _changes(lid, lp, seen[lid])) is not None]
            if items or answered:
                try:
                    conn.send(("update", items, answered))
                except (OSError, ValueError):
                    break
        if trim_at is not None and now >= trim_at and not busy:
            trim_at = None
            release_freed_memory()
        if not busy:
            conn.poll(min(tick_s, max(0.0, next_publish - time.perf_counter())))  # rest; a command wakes it
    group.stop()


if __name__ == "__main__":
    serve_loops(Connection(int(sys.argv[1])), float(sys.argv[2]))
