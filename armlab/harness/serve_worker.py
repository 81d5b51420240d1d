"""One source tree's side of :mod:`armlab.harness.serve_bench`; run as a script, not imported.

    python armlab/harness/serve_worker.py TREE SESSIONS CONTROLLER

Imports ``armlab`` from TREE (so the bench can time another checkout beside this one), serves
SESSIONS sandbox sessions on a free port and prints ``{"url": ...}``; then answers one JSON
line per command read from stdin:

``{"phase": KIND, "seconds": S, "profile": PATH|null}``: feed every session a moving arm for
S wall seconds and draw ``KIND`` — ``scene``, ``plots`` or ``text`` alone at the app's sandbox
rate of that kind, or ``app`` (the app's own pump, ``LabApp._run``) — then report the CPU of
the pump thread and of viser's event-loop thread and how many frames, plot refreshes and text
updates were drawn. ``{"ready": N}`` waits until N sessions are built.

No physics runs while measuring: one session's arm was simulated before (EPC on a step
program) and its published statuses and recorded rows are replayed to every session at real
time, each from its own point of the trajectory. The sessions' own loops stay paused.

Leans on the lab's private parts, as a bench may: ``LabApp._builder`` (sessions are built while
no pump runs), ``LabApp._run`` and ``_stop`` (the app phase), a loop's ``_status``, ``_step``,
``_push`` and ``record`` (what is replayed), and viser's event loop (its thread's CPU).
"""

from __future__ import annotations

import asyncio
import cProfile
import json
import sys
import threading
import time

TREE, SESSIONS, CONTROLLER = sys.argv[1], int(sys.argv[2]), sys.argv[3]
sys.path.insert(0, TREE)

from armlab import params as P  # noqa: E402  (after the tree is on the path)
from armlab.lab import app as lab_app  # noqa: E402
from armlab.lab.backlog import MAX_BACKLOG_BYTES, unsent_bytes  # noqa: E402
from armlab.lab.loop import LabLoop  # noqa: E402
from armlab.lab.program import TargetProgram  # noqa: E402

try:  # a tree whose pump wakes viser's loop once a pass (armlab.lab.wake); else a window each
    from armlab.lab.wake import Wakes  # noqa: E402
except ImportError:
    Wakes = None

TICK_S = 0.005  # a replayed status every 5 ms of simulated (and wall) time, as a sandbox loop publishes
OFFSET_TICKS = 53  # session i starts i·53 ticks (0.265 s) further into the trajectory


def record_trajectory(seconds: float):
    """Statuses (one per tick), the step and push being measured at each, the rows recorded."""
    loop = LabLoop(P.resolve({}), controller=CONTROLLER)
    loop._program = TargetProgram("steps", 30.0, 4.0)
    loop._reset_run()
    steps = int(round(TICK_S / loop.dt))
    ticks, counts = [], []
    for _ in range(int(seconds / TICK_S)):
        loop._advance(steps)
        loop._publish()
        ticks.append((loop._status, loop._step, loop._push))
        counts.append(len(loop.record))
    columns, rows = loop.record.table()
    return ticks, counts, columns, rows


class Feeder:
    """Replays the trajectory into every session's (paused) loop at real time."""

    def __init__(self, sessions, trajectory):
        self.loops = [s.loop for s in sessions]
        self.ticks, self.counts, self.columns, self.rows = trajectory
        self.offsets = [(i * OFFSET_TICKS) % len(self.ticks) for i in range(len(self.loops))]
        self.at = [-1] * len(self.loops)  # the tick each loop shows
        self.base = 0
        self._stop = threading.Event()
        self._thread = None

    def _show(self, i: int, tick: int) -> None:
        loop, n_ticks = self.loops[i], len(self.ticks)
        tick %= n_ticks
        prev = self.at[i]
        rec = loop.record
        if prev < 0 or tick < prev:  # first or wrapped round: the record starts again
            rec.clear(self.columns)
            first = 0
        else:
            first = self.counts[prev]
        for row in self.rows[first:self.counts[tick]]:
            rec.append(row)
        status, step, push = self.ticks[tick]
        loop._step, loop._push = step, push
        loop._status = status
        self.at[i] = tick

    def start(self) -> None:
        self._stop.clear()
        for i in range(len(self.loops)):
            self._show(i, self.base + self.offsets[i])
        self._thread = threading.Thread(target=self._run, name="bench-feeder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0, base0 = time.perf_counter(), self.base
        while not self._stop.is_set():
            self.base = base0 + int((time.perf_counter() - t0) / TICK_S)
            for i in range(len(self.loops)):
                self._show(i, self.base + self.offsets[i])
            self._stop.wait(TICK_S)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def thread_cpu(ident: int) -> float:
    return time.clock_gettime(time.pthread_getcpuclockid(ident))


def viser_loop(app):
    return app.server._websock_server._background_event_loop


def viser_thread_ident(app) -> int:
    async def ident():
        return threading.get_ident()
    return asyncio.run_coroutine_threadsafe(ident(), viser_loop(app)).result(5.0)


class Counting:
    """Wraps a session's draw_* to count its calls (an instance attribute shadows the method)."""

    def __init__(self, sessions):
        self.calls = {"scene": 0, "plots": 0, "text": 0}
        for s in sessions:
            for kind, name in (("scene", "draw_scene"), ("plots", "draw_plots"), ("text", "draw_text")):
                setattr(s, name, self._wrap(kind, getattr(s, name)))

    def _wrap(self, kind, fn):
        def counted():
            self.calls[kind] += 1
            fn()
        return counted


def own_pump(app, sessions, kind: str, stop: threading.Event, profile) -> None:
    """One kind of drawing at the app's sandbox rate for it, as ``LabApp._run`` draws it (a
    window per session, a tab behind on the wire skipped)."""
    if profile is not None:
        profile.enable()
    hz = lab_app.SANDBOX_SCENE_HZ / {"scene": 1, "plots": lab_app.SANDBOX_PLOT_EVERY,
                                     "text": lab_app.SANDBOX_TEXT_EVERY}[kind]
    period, next_t = 1.0 / hz, time.perf_counter()
    draw = {"scene": "draw_scene", "plots": "draw_plots", "text": "draw_text"}[kind]
    wakes = Wakes() if Wakes is not None else None
    while not stop.is_set():
        for cid, s in sessions.items():
            if unsent_bytes(app.server, cid) > MAX_BACKLOG_BYTES:
                s.skipped += 1
                continue
            with (wakes.window(s.target) if wakes is not None else s.target.atomic()):
                getattr(s, draw)()
        if wakes is not None:
            wakes.wake()
        next_t += period
        delay = next_t - time.perf_counter()
        if delay < -period:
            next_t = time.perf_counter()
        stop.wait(max(delay, 0.0))
    if profile is not None:
        profile.disable()


def app_pump(app, profile) -> None:
    if profile is not None:
        profile.enable()
    app._run()
    if profile is not None:
        profile.disable()


def measure(app, sessions, feeder, counting, kind: str, seconds: float, profile_path) -> dict:
    viser_ident = viser_thread_ident(app)
    pump_prof = cProfile.Profile(time.thread_time) if profile_path else None  # CPU, not GIL waits
    viser_prof = cProfile.Profile(time.thread_time) if profile_path else None
    stop = threading.Event()
    if kind == "app":
        app._stop.clear()
        pump = threading.Thread(target=app_pump, args=(app, pump_prof), name="armlab-pump", daemon=True)
    else:
        pump = threading.Thread(target=own_pump, args=(app, sessions, kind, stop, pump_prof),
                                name="armlab-pump", daemon=True)
    feeder.start()
    pump.start()
    time.sleep(1.0)  # warm-up: every tab has its page drawn once
    if viser_prof is not None:
        viser_loop(app).call_soon_threadsafe(viser_prof.enable)
    calls0 = dict(counting.calls)
    frames0 = sum(s.frames for s in sessions.values())
    plots0 = sum(s.plot_updates for s in sessions.values())
    skipped0 = sum(s.skipped for s in sessions.values())
    print(json.dumps({"mark": True}), flush=True)
    w0, p0, v0 = time.perf_counter(), thread_cpu(pump.ident), thread_cpu(viser_ident)
    time.sleep(seconds)
    wall = time.perf_counter() - w0
    pump_s, viser_s = thread_cpu(pump.ident) - p0, thread_cpu(viser_ident) - v0
    calls = {k: v - calls0[k] for k, v in counting.calls.items()}
    frames = sum(s.frames for s in sessions.values()) - frames0
    plots = sum(s.plot_updates for s in sessions.values()) - plots0
    skipped = sum(s.skipped for s in sessions.values()) - skipped0
    if viser_prof is not None:
        done = threading.Event()
        viser_loop(app).call_soon_threadsafe(lambda: (viser_prof.disable(), done.set()))
        done.wait(5.0)
    if kind == "app":
        app._stop.set()
    stop.set()
    pump.join(10.0)
    feeder.stop()
    if profile_path:
        pump_prof.dump_stats(f"{profile_path}.pump")
        viser_prof.dump_stats(f"{profile_path}.viser")
    return {"phase": kind, "wall_s": wall, "pump_cpu_s": pump_s, "viser_cpu_s": viser_s,
            "frames": frames, "plot_updates": plots, "text_updates": calls["text"],
            "scene_calls": calls["scene"], "skipped": skipped, "sessions": len(sessions)}


def main() -> None:
    app = lab_app.LabApp(port=0, mode="sandbox", controller=CONTROLLER, max_sessions=SESSIONS,
                         autoplay=False)
    app._builder.start()  # the sessions are built as tabs arrive; the pump runs only while measured
    trajectory = record_trajectory(60.0)
    print(json.dumps({"url": app.url, "armlab": sys.modules["armlab"].__file__}), flush=True)
    sessions = feeder = counting = None
    try:
        for line in sys.stdin:
            cmd = json.loads(line)
            if "ready" in cmd:
                deadline = time.monotonic() + 60 + 2 * cmd["ready"]
                while len(app.sessions()) < cmd["ready"] and time.monotonic() < deadline:
                    time.sleep(0.1)
                sessions = app.sessions()
                feeder = Feeder(list(sessions.values()), trajectory)
                counting = Counting(sessions.values())
                print(json.dumps({"sessions": len(sessions)}), flush=True)
            else:
                print(json.dumps(measure(app, sessions, feeder, counting, cmd["phase"], cmd["seconds"],
                                         cmd.get("profile"))), flush=True)
    finally:
        app._stop.set()
        app.stop()


if __name__ == "__main__":
    main()
