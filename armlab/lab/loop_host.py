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
import traceback
from multiprocessing.connection import Connection
from pathlib import Path

from .. import params as P
from .loop import (LabEvent, LabStatus, LabLoop, LoopGroup, LoopReader, _new_status, check_controller,
                   check_drag, check_program, check_pulse, check_setting, check_speed, check_trial)
from .memory import release_freed_memory
from .record import RunRecord

PUBLISH_S = 0.02  # the loop process sends what changed 50 times a second: the pump draws at 20 Hz
PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])  # where this armlab is imported from
START_TIMEOUT_S = 60.0  # a new loop: the process's start (imports) and the controller's reset
TRIM_AFTER_S = 1.0  # the loop process hands freed memory back this long after an arm left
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

    def __init__(self, link: "_Link", lid: int, model_path, dt: float, record_every: int,
                 columns: list[str], capacity: int):
        self._link, self._lid = link, lid
        self.model_path, self.dt, self.record_every = model_path, dt, record_every
        self.record = RunRecord(columns, capacity)
        self._events: queue.Queue[LabEvent] = queue.Queue()
        self._step = self._push = None
        self._status: LabStatus | None = None
        self._stopped = False
        self._lost = False

    # --- commands (any thread) ---------------------------------------------------------------------
    def _call(self, method: str, *args) -> None:
        if self._lost or self._stopped or self._link.broken:
            return  # its page is told once (the status line and a notice); a click does nothing
        self._link.send(("call", self._lid, method, args))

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
        return self._link.request(("flush", self._lid), timeout) is not None

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self, group=None) -> "RemoteLoop":
        return self  # the host started it in the loop process

    def stop(self, timeout: float = 5.0) -> None:
        if not self._stopped:
            self._stopped = True
            self._link.forget(self._lid)

    @property
    def alive(self) -> bool:
        return not (self._stopped or self._lost) and self._link.alive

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
        old = self._status  # None before the first item, which carries values and program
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


class _Link:
    """One loop process, the socket to it, its reader and writer threads, the loops it runs.

    A process that ended is a link that ended: its threads tell only its own loops and waiters,
    so a new process started meanwhile (the next tab's) is never mistaken for the one that died.
    """

    def __init__(self, tick_s: float):
        # A new interpreter running this module, not multiprocessing's spawn: spawn imports the
        # caller's __main__ again, which an unguarded script (a notebook cell, a bench) would run
        # twice; nor fork, which would copy viser's threads' locks mid-use. The same armlab as
        # this process's (a checkout, a base tree on PYTHONPATH), and the same working directory:
        # a relative model path means what it meant here.
        ours, theirs = socket.socketpair()
        path = os.pathsep.join(p for p in (PACKAGE_PARENT, os.environ.get("PYTHONPATH", "")) if p)
        self.proc = subprocess.Popen([sys.executable, "-m", "armlab.lab.loop_host", str(theirs.fileno()), repr(tick_s)],
                                     pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL,
                                     env={**os.environ, "PYTHONPATH": path})
        theirs.close()
        self.conn = Connection(ours.detach())
        self.loops: dict[int, RemoteLoop] = {}
        self.replies: dict[int, list] = {}  # request id → [event, reply, adopt]
        self.lock = threading.Lock()
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()  # messages for the writer thread
        self.broken = False
        self.stopping = False
        self.threads = [threading.Thread(target=self._read, name="armlab-loop-host", daemon=True),
                        threading.Thread(target=self._write, name="armlab-loop-send", daemon=True)]
        for t in self.threads:
            t.start()

    @property
    def alive(self) -> bool:
        return not self.broken and self.proc.poll() is None

    def send(self, message: tuple) -> None:
        """Queue ``message`` for the loop process (the writer thread sends what queued together)."""
        if self.broken:
            raise LoopProcessLost("the simulation process has stopped")
        self.outbox.put(message)

    def request(self, message: tuple, timeout: float, adopt=None):
        """Send ``message`` with a request id; its reply (made by ``adopt(reply)`` on the reader
        thread when given), or None (no reply within ``timeout``, or the process ended)."""
        rid = next(_IDS)
        waiter = self.replies[rid] = [threading.Event(), None, adopt]
        try:
            self.send((message[0], rid) + message[1:])
            waiter[0].wait(timeout)
            return waiter[1]
        except LoopProcessLost:
            return None
        finally:
            waiter[2] = None  # a reply arriving now is not adopted: nobody waits for it
            self.replies.pop(rid, None)

    def forget(self, lid: int) -> None:
        """Stop loop ``lid`` there and stop mirroring it here."""
        with self.lock:
            self.loops.pop(lid, None)
        try:
            self.send(("stop", lid))
        except LoopProcessLost:
            pass  # the process is gone, and the loop with it

    def stop(self, timeout: float) -> None:
        self.stopping = True
        self.outbox.put(("quit",))
        self.outbox.put(None)  # and the writer thread ends
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout)
        for t in self.threads:
            t.join(timeout)

    def _write(self) -> None:
        """The writer thread: a GUI callback only queues, so it never waits on the pipe (nor for
        the interpreter lock after a write); a slider storm goes as a few batches."""
        while True:
            batch = [self.outbox.get()]
            while not self.outbox.empty():
                batch.append(self.outbox.get_nowait())
            last = None in batch
            batch = [m for m in batch if m is not None]
            try:
                if batch:
                    self.conn.send(batch)
            except (OSError, ValueError):  # the process is gone: the reader tells its loops
                self.broken = True
                return
            except Exception:  # a message that cannot go (unpicklable): drop it alone
                for message in batch:
                    try:
                        self.conn.send([message])
                    except (OSError, ValueError):
                        self.broken = True
                        return
                    except Exception as exc:
                        print(f"armlab lab: a command for the simulation could not be sent and was "
                              f"dropped ({type(exc).__name__}: {exc})", file=sys.stderr)
            if last:
                return

    def _read(self) -> None:
        """The reader thread: mirror every batch; when the process ends, tell its loops."""
        why = None
        while True:
            try:
                _, items, replies = self.conn.recv()
            except (EOFError, OSError):
                break
            except Exception as exc:  # a batch that cannot be read: the stream is lost from here
                why = f"{type(exc).__name__}: {exc}"
                break
            waiters = []
            for rid, reply in replies:
                waiter = self.replies.get(rid)
                if waiter is None:
                    continue
                try:
                    waiter[1] = reply if waiter[2] is None else waiter[2](reply)
                except Exception as exc:  # the new arm could not be mirrored: its tab is told
                    waiter[1] = (False, ("RuntimeError", f"{type(exc).__name__}: {exc}"))
                waiters.append(waiter)
            for item in items:
                loop = self.loops.get(item[0])
                if loop is None:
                    continue
                try:
                    loop._receive(item)
                except Exception as exc:  # that arm's mirror is lost, not the others'
                    self.forget(item[0])
                    loop._end(f"its view here failed ({type(exc).__name__}: {exc})")
            for waiter in waiters:  # after the items: a flushed status is mirrored first
                waiter[0].set()
        self._ended(why)

    def _ended(self, why: str | None) -> None:
        self.broken = True
        self.outbox.put(None)  # this link's writer ends
        if self.proc.poll() is None and not self.stopping:
            self.proc.kill()  # the stream broke but the process lives on: end it
        try:
            code = self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            code = None
        with self.lock:
            lost, self.loops = list(self.loops.values()), {}
        for waiter in list(self.replies.values()):
            waiter[0].set()  # nothing more will answer them
        if self.stopping:
            return
        message = f"the simulation process ended (exit code {code}{'; ' + why if why else ''})"
        print(f"armlab lab: {message}", file=sys.stderr)
        for loop in lost:
            loop._end(message)


_IDS = itertools.count(1)  # loop and request ids, unique across the processes of a lab


class LoopHost:
    """The loop process and the mirrors of its loops. ``new_loop()`` per tab; ``stop()`` at the end.

    Takes the place of a :class:`LoopGroup` in the lab (``len()``, ``alive``, ``stop()``); if the
    process ends, its arms are told and the next ``new_loop()`` starts a new one.
    """

    def __init__(self, tick_s: float = 0.005):
        self.tick_s = tick_s
        self._started = threading.Lock()  # one start at a time
        self._stopping = False
        self._link = _Link(tick_s)

    def __len__(self) -> int:
        return len(self._link.loops)

    @property
    def alive(self) -> bool:
        return self._link.alive

    @property
    def pid(self) -> int | None:
        return self._link.proc.pid

    def new_loop(self, values: dict | None = None, controller: str = "constant",
                 model_path: str | Path | None = None) -> RemoteLoop:
        """A LabLoop made and started in the loop process (a new process if the last one ended);
        raises what making it raised there (a bad value: ParamError)."""
        values = check_setting(values or {}, controller)  # refused here, in one line, as LabLoop would
        with self._started:
            if not self._link.alive and not self._stopping:
                self._link = _Link(self.tick_s)
            link = self._link
        lid = next(_IDS)

        def adopt(reply):  # on the reader thread, before the batch's items: none is missed
            ok, payload = reply
            if not ok:
                return reply
            dt, record_every, columns, capacity, first = payload
            loop = RemoteLoop(link, lid, model_path, dt, record_every, columns, capacity)
            loop._receive(first)
            with link.lock:
                link.loops[lid] = loop
            return True, loop

        reply = link.request(("new", lid, values, controller, None if model_path is None else str(model_path)),
                             START_TIMEOUT_S, adopt)
        if reply is None:
            link.forget(lid)  # made there after all, later: not left running unseen
            raise LoopProcessLost("the simulation process did not answer; reload the page to try again")
        ok, payload = reply
        if not ok:
            kind, message = payload
            raise (P.ParamError if kind == "ParamError" else RuntimeError)(message)
        return payload

    def stop(self, timeout: float = 5.0) -> None:
        self._stopping = True
        self._link.stop(timeout)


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


def _send_one_by_one(conn, items: list[tuple], answered: list, loops: dict[int, LabLoop]) -> bool:
    """Send a batch item by item, failing the loop whose item cannot go; False: the pipe is gone."""
    try:
        conn.send(("update", [], answered))
        for item in items:
            try:
                conn.send(("update", [item], []))
            except (OSError, ValueError):
                raise
            except Exception as exc:
                loop = loops.get(item[0])
                if loop is not None:
                    loop._fail("Simulation error", f"its state could not be sent: {type(exc).__name__}: {exc}", exc)
    except (OSError, ValueError):
        return False
    return True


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
            _, rid, lid, values, controller, model_path = message
            try:
                loop = LabLoop(values, controller, model_path)  # stepped by the group, at its turn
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

    def handled(message) -> bool:
        """``handle(message)``; an unexpected failure is that loop's (told there), not the process's."""
        try:
            return handle(message)
        except Exception as exc:
            traceback.print_exception(exc)
            loop = loops.get(message[1]) if isinstance(message, tuple) and len(message) > 1 else None
            if isinstance(loop, LabLoop):
                loop._events.put(LabEvent("warning", "Not applied", f"{type(exc).__name__}: {exc}"))
            return True

    def changes() -> list[tuple]:
        items = []
        for lid, loop in list(loops.items()):
            try:
                item = _changes(lid, loop, seen[lid])
            except Exception as exc:  # that loop pauses with the reason; the others publish on
                loop._fail("Simulation error", f"{type(exc).__name__}: {exc}", exc)
                continue
            if item is not None:
                items.append(item)
        return items

    running = True
    while running:
        try:
            while running and conn.poll(0):
                for message in conn.recv():
                    running = running and handled(message)
        except (EOFError, OSError):  # the lab process is gone
            break
        busy = group.turn()
        now = time.perf_counter()
        if replies or now >= next_publish:
            next_publish = now + PUBLISH_S
            answered, replies[:] = list(replies), []
            items = changes()
            if items or answered:
                try:
                    conn.send(("update", items, answered))
                except (OSError, ValueError):  # the lab process is gone
                    break
                except Exception:  # one item that cannot be sent (unpicklable): fail that loop alone
                    if not _send_one_by_one(conn, items, answered, loops):
                        break
        if trim_at is not None and now >= trim_at and not busy:
            trim_at = None
            release_freed_memory()
        if not busy:
            conn.poll(min(tick_s, max(0.0, next_publish - time.perf_counter())))  # rest; a command wakes it
    group.stop()


if __name__ == "__main__":
    serve_loops(Connection(int(sys.argv[1])), float(sys.argv[2]))
