"""The lab's simulation loop: one thread owns the arm, everything else sends it commands.

No viser here. GUI callbacks (any thread, any order) call the command methods, which validate
and queue; the loop thread applies queued commands between 1 ms physics steps, paces the steps
to wall-clock × speed, records the run, and publishes an immutable :class:`LabStatus`. Nothing
a user sets can end the thread: a diverged arm or a failing controller pauses the run with the
reason, and the next Reset starts clean.
"""

from __future__ import annotations

import math
import queue
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import params as P
from ..controllers import CONTROLLERS, make_controller
from ..metrics import disturbance_info, step_info
from ..plant import plant_values  # the plant also carries the payload EPC is not told about
from ..sim import ArmSim, Snapshot
from .program import TargetProgram
from .record import RunRecord

SPEED_RANGE = (0.1, 10.0)  # × real time
RECORD_EVERY = 10  # steps per recorded row: 10 ms at the 1 ms timestep
TICK_S = 0.002  # wall time between pacing checks; commands wait at most this long when running
MAX_LAG_S = 0.25  # wall seconds behind schedule before the pace is re-anchored (frames dropped)
CATCH_UP_S = 0.02  # wall seconds of the dropped backlog still simulated at a re-anchor
TRIAL_RANGE_S = (0.1, 120.0)
PULSE_RANGE = (-20.0, 20.0, 0.001, 2.0)  # N·m min, max; s min, max
TRIAL_CHUNK = 500  # physics steps of a trial between publishes (~7 ms of CPU)

TARGET_COLUMN = "lab.target_deg"  # recorded for the plots; not part of the CSV export
TORQUE_COLUMN = "applied_torque"  # N·m on the elbow from a push or a drag (in the lab's CSV)
DRAG_STIFFNESS = 20.0  # N·m per rad between the forearm and the pointer while dragged
DRAG_DAMPING = 0.5  # N·m·s per rad: the pull does not swing the arm by itself
DRAG_MAX_NM = 20.0  # as strong as the strongest push


# --- what a command may carry: checked where it is given (any thread), so a bad value is refused
# at once with the reason, whichever engine then applies it (this thread or the loop process) ---
def check_setting(values: dict[str, object], controller: str | None) -> dict[str, float]:
    checked = P.resolve(values)  # defaults for anything unnamed: a setting is complete
    if controller is not None:
        check_controller(controller)
    return checked


def check_controller(name: str) -> str:
    if name not in CONTROLLERS:
        raise P.ParamError(f"unknown controller '{name}'; choose from {', '.join(CONTROLLERS)}")
    return name


def _within(value: object, bounds: tuple[float, float], what: str, unit: str) -> float:
    lo, hi = bounds
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise P.ParamError(f"{what} {value!r} is not a number") from None
    if not (lo <= v <= hi):
        raise P.ParamError(f"{what} {value} is outside [{lo:g}, {hi:g}] {unit}")
    return v


def check_speed(speed: object) -> float:
    return _within(speed, SPEED_RANGE, "speed", "× real time")


def check_trial(duration_s: object) -> float:
    return _within(duration_s, TRIAL_RANGE_S, "trial length", "s")


def check_pulse(torque_nm: object, duration_s: object) -> tuple[float, float]:
    tlo, thi, dlo, dhi = PULSE_RANGE
    if not (tlo <= torque_nm <= thi and dlo <= duration_s <= dhi):
        raise P.ParamError(f"pulse must be within [{tlo:g}, {thi:g}] N·m for [{dlo:g}, {dhi:g}] s")
    return float(torque_nm), float(duration_s)


def check_drag(angle_rad: object) -> float | None:
    if angle_rad is not None and not math.isfinite(float(angle_rad)):
        raise P.ParamError(f"drag angle {angle_rad} is not a finite number")
    return None if angle_rad is None else float(angle_rad)


def check_program(kind: str, other_deg: float, period_s: float) -> TargetProgram:
    try:
        program = TargetProgram(kind, float(other_deg), float(period_s))
    except ValueError as exc:
        raise P.ParamError(str(exc)) from None
    P.check_value("target_deg", other_deg)
    return program


@dataclass(frozen=True)
class LabEvent:
    """Something the user should be told once: ``kind`` is info, warning or error."""

    kind: str
    title: str
    message: str


@dataclass(frozen=True)
class LabStatus:
    """What the UI may know about the simulation at one moment (a copy, never live state)."""

    snapshot: Snapshot
    target_deg: float
    values: dict[str, float]
    controller: str
    playing: bool
    speed: float
    paused_reason: str  # why the loop stopped itself ("" when the user paused or it is running)
    diverged: bool
    trial_running: bool
    whole_run: bool  # the record is a finished trial: plot all of it, not a rolling window
    program: TargetProgram
    pulse_active: bool
    achieved_speed: float  # simulated s per wall s over the last second of play
    lag_s: float  # simulated seconds the loop is behind its schedule now (caught up next ticks)
    dropped_s: float  # simulated seconds skipped since start because the CPU could not keep up
    steps: int  # physics steps since the server started
    setting: int  # increases when the controls must be resynced: preset, upload, a refused value
    version: int  # increases whenever anything above changes
    pid_band: int = -1  # the GSC family: 0 = PID not acting, 1–3 = its Table 1 band; -1 = no PID
    run: int = 0  # the record's generation: increases with every new run


def _new_status(**fields) -> LabStatus:
    """``LabStatus(**fields)``, every field given, without the frozen ``__init__``'s
    ``object.__setattr__`` per field: half the cost of a publish, once per turn of every session."""
    status = object.__new__(LabStatus)
    status.__dict__.update(fields)
    return status


@dataclass(frozen=True)
class RunCopy:
    """The current run read as one: its rows and the setting and metrics that belong to them."""

    columns: list[str]
    rows: np.ndarray  # (n, len(columns)), one row per 10 ms
    controller: str
    values: dict[str, float]
    step_metrics: dict | None
    disturbance_metrics: dict | None


@dataclass
class _Step:
    """The step response being measured: from when and where to which target."""

    start_s: float
    initial_deg: float
    target_deg: float


@dataclass(frozen=True)
class _Push:
    """A torque pulse being answered: when it ran and the angle it pushed the arm away from."""

    start_s: float
    end_s: float
    reference_deg: float


@dataclass
class _Pace:
    """Maps wall-clock to simulated time: sim = sim0 + (wall − wall0)·speed."""

    wall0: float = 0.0
    sim0: float = 0.0
    samples: deque = field(default_factory=deque)  # (wall, sim) of the last second, for the rate

    def anchor(self, sim_time: float) -> None:
        self.wall0, self.sim0 = time.perf_counter(), sim_time
        self.samples.clear()

    def due(self, speed: float) -> float:
        return self.sim0 + (time.perf_counter() - self.wall0) * speed

    def sample(self, sim_time: float) -> float:
        now = time.perf_counter()
        self.samples.append((now, sim_time))
        while self.samples and now - self.samples[0][0] > 1.0:
            self.samples.popleft()
        (w0, s0), (w1, s1) = self.samples[0], self.samples[-1]
        return (s1 - s0) / (w1 - w0) if w1 - w0 > 0.2 else math.nan


class LoopReader:
    """What any thread may read of a loop: its published status, events, run and metrics.

    Shared by the loop itself and by a :class:`~armlab.lab.loop_host.RemoteLoop` (the same
    loop run in the loop process, its status and record mirrored here). A subclass keeps
    ``_status``, ``record``, ``_events``, ``_step`` and ``_push`` current.
    """

    _status: LabStatus
    record: RunRecord
    _events: queue.Queue
    _step: _Step
    _push: _Push | None

    # --- reading (any thread) --------------------------------------------------------------------
    def status(self) -> LabStatus:
        return self._status

    def pop_events(self) -> list[LabEvent]:
        out = []
        while True:
            try:
                out.append(self._events.get_nowait())
            except queue.Empty:
                return out

    def current_run(self, attempts: int = 50) -> RunCopy:
        """The current run's rows, controller, values and metrics, all of one run.

        Read from another thread while the loop may start a new run: a copy whose rows and
        status disagree on the run is read again (the loop publishes right after a reset).
        """
        for _ in range(attempts):
            s = self._status
            generation, columns, rows = self.record.generation_table()
            step, push = self.step_metrics(), self.disturbance_metrics()
            if generation == s.run == self._status.run == self.record.generation:
                return RunCopy(columns, rows, s.controller, s.values, step, push)
            time.sleep(0.005)
        raise P.ParamError("the run kept restarting while it was being copied; try again")

    def run_table(self) -> tuple[list[str], np.ndarray]:
        """The current run as ``armlab run --csv`` has it: (columns, rows), one row per 10 ms."""
        columns, rows = self.record.table()
        keep = [i for i, c in enumerate(columns) if not c.startswith("lab.")]
        return [columns[i] for i in keep], rows[:, keep]

    def step_metrics(self) -> dict | None:
        """DESIGN §4 metrics of the step being answered now, or None (no step to measure)."""
        step, status, push = self._step, self._status, self._push
        if status.program.kind == "sine":
            return None
        _, rows = self.record.since("time", step.start_s, ("time", "angle"))
        if push is not None and push.start_s >= step.start_s:  # a push is measured on its own
            rows = rows[rows[:, 0] < push.start_s]
        if len(rows) < 3:
            return None
        t = rows[:, 0] - step.start_s
        q = np.degrees(rows[:, 1])
        try:
            return step_info(t, q, step.target_deg, step.initial_deg)
        except Exception:  # a metric must never take the UI down
            return None

    def disturbance_metrics(self) -> dict | None:
        """Peak deviation and recovery time of the last push of this run, or None (no push)."""
        push = self._push
        if push is None:
            return None
        _, rows = self.record.since("time", push.start_s, ("time", "angle"))
        if len(rows) < 2:
            return None
        try:
            return disturbance_info(rows[:, 0], np.degrees(rows[:, 1]), push.start_s, push.end_s,
                                    push.reference_deg)
        except Exception:  # a metric must never take the UI down
            return None

    def wait_for(self, predicate: Callable[[LabStatus], bool], timeout: float = 10.0) -> bool:
        """Block until ``predicate(status)`` holds (True) or ``timeout`` wall seconds pass."""
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            if predicate(self._status):
                return True
            time.sleep(0.005)
        return predicate(self._status)


class LabLoop(LoopReader):
    """The arm, its controller, the run record and the pacing, owned by one thread."""

    def __init__(self, values: dict[str, float] | None = None, controller: str = "constant",
                 model_path: str | Path | None = None, record_every: int = RECORD_EVERY,
                 tick_s: float = TICK_S):
        self.model_path = model_path
        self.record_every = record_every
        self.tick_s = tick_s  # wall s between pacing checks: longer = fewer wake-ups under the GIL
        self.drain_budget_s = math.inf  # wall s of commands applied per turn (a group sets a budget)
        # replaced, never changed in place: the published LabStatus shares it
        self._values = P.resolve(values or {})
        self.sim = ArmSim(plant_values(self._values), model_path)  # touched only by the loop thread once started
        self.dt = self.sim.dt
        self._commands: queue.Queue[tuple[float, Callable[[], None]]] = queue.Queue()
        self._pending: dict[str, float] | None = None  # parameter changes still open for merging
        self._pending_lock = threading.Lock()
        self.latencies_ms: deque[float] = deque(maxlen=200)  # queue → applied, last commands
        self._events: queue.Queue[LabEvent] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._group: LoopGroup | None = None
        self._stop = threading.Event()
        self._trial_left = 0  # steps of the running trial still to simulate
        self._trial_s = 0.0
        self._speed = 1.0
        self._playing = False
        self._paused_reason = ""
        self._trial_running = False
        self._whole_run = False
        self._program = TargetProgram()
        self._program_t0 = 0.0
        self._pulse = (0.0, -1.0)  # torque N·m, end time s
        self._push: _Push | None = None  # the last pulse of this run, for its own metrics
        self._steps = 0
        self._version = 0
        self._setting = 0
        self._dropped = 0.0
        self._achieved = math.nan
        self._pace = _Pace()
        self.record = RunRecord(Snapshot.columns() + [TORQUE_COLUMN, TARGET_COLUMN])
        self._drag_rad: float | None = None  # where the pointer pulls the forearm to, while held
        self._torque = 0.0  # applied on the last step
        self._controller_name = ""
        self._use_controller(controller)

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self, group: "LoopGroup | None" = None) -> "LabLoop":
        """Run on a thread of its own, or (``group``) be stepped by a group's one thread."""
        if self._thread is None and self._group is None:
            if group is not None:
                self._group = group
                group.add(self)
            else:
                self._thread = threading.Thread(target=self._run, name="armlab-sim", daemon=True)
                self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (its thread, or its place in a group) and wait for it; safe to call twice."""
        self._stop.set()
        self._send(lambda: None)  # wake a paused loop
        if self._thread is not None:
            self._thread.join(timeout)
        if self._group is not None:
            self._group.remove(self)

    @property
    def alive(self) -> bool:
        if self._group is not None:
            return not self._stop.is_set() and self._group.alive
        return self._thread is not None and self._thread.is_alive()

    # --- commands (any thread) -------------------------------------------------------------------
    def _send(self, command: Callable[[], None]) -> None:
        with self._pending_lock:
            self._pending = None  # later parameter changes queue after this command
            self._commands.put((time.perf_counter(), command))

    def set_param(self, name: str, value: object) -> float:
        """Queue one parameter change; raises ParamError at once if it is not valid.

        Changes queued back to back are merged (the newest value of each name wins), so a
        slider storm costs the loop one reconfiguration per turn, not one per message.
        """
        v = P.check_value(name, value)
        with self._pending_lock:
            if self._pending is None:
                batch = self._pending = {}
                self._commands.put((time.perf_counter(), lambda: self._apply_batch(batch)))
            self._pending[name] = v
        return v

    def _apply_batch(self, batch: dict[str, float]) -> None:
        with self._pending_lock:
            if self._pending is batch:
                self._pending = None  # sealed: what comes next goes into a new batch
            changes = dict(batch)
        refused = []
        for name, v in changes.items():  # one by one: a refused value does not take others with it
            try:
                self._apply_values({name: v})
            except P.ParamError as exc:
                refused.append(str(exc))
        if refused:
            raise P.ParamError("; ".join(refused))

    def set_params(self, values: dict[str, object], controller: str | None = None) -> None:
        """Queue a whole setting (preset, upload); all validated first, so none or all apply.
        The run restarts from the initial angle."""
        checked = check_setting(values, controller)

        def apply():
            self._values = checked
            self._setting += 1
            self.sim.configure(plant_values(self._values))
            self._use_controller(controller or self._controller_name)

        self._send(apply)

    def set_controller(self, name: str) -> None:
        """Queue a switch of controller; the run restarts from the initial angle."""
        check_controller(name)
        self._send(lambda: self._use_controller(name))

    def play(self) -> None:
        self._send(self._play)

    def pause(self) -> None:
        self._send(lambda: self._set_playing(False))

    def step(self, n: int = 1) -> None:
        """Queue ``n`` physics steps taken at once (pauses first)."""
        self._send(lambda: (self._set_playing(False), self._advance(int(n))))

    def reset(self) -> None:
        self._send(self._reset_run)

    def set_speed(self, speed: float) -> None:
        s = check_speed(speed)
        self._send(lambda: self._set_speed(s))

    def run_trial(self, duration_s: float) -> None:
        """Queue a whole trial from the initial angle, simulated as fast as the CPU allows."""
        d = check_trial(duration_s)
        self._send(lambda: self._trial(d))

    def pulse(self, torque_nm: float, duration_s: float) -> None:
        """Queue a torque pulse on the elbow (flexing positive), e.g. a push on the hand."""
        torque, duration = check_pulse(torque_nm, duration_s)
        self._send(lambda: self._start_pulse(torque, duration))

    def drag(self, angle_rad: float | None) -> None:
        """Queue a pull of the forearm toward ``angle_rad`` (a spring, while the pointer holds
        it, as MuJoCo's viewers perturb a body); None releases it."""
        target = check_drag(angle_rad)
        self._send(lambda: setattr(self, "_drag_rad", target))

    def set_program(self, kind: str, other_deg: float = 30.0, period_s: float = 4.0) -> None:
        program = check_program(kind, other_deg, period_s)
        self._send(lambda: self._set_program(program))

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every command queued so far has been applied and its status published."""
        done = threading.Event()
        self._send(lambda: (self._publish(), done.set()))
        return done.wait(timeout)

    # --- the loop thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception as exc:  # last line of defence: report, pause, keep serving
                self._fail("Simulation error", f"{type(exc).__name__}: {exc}", exc)

    def _tick(self) -> None:
        """One turn of the loop's own thread: wait for a command when idle, else work and nap."""
        if not self._playing and not self._trial_left:
            try:
                item = self._commands.get(timeout=0.05)
            except queue.Empty:
                return
            self._apply(*item)
            self._drain()
            self._publish()
            return
        self.work()
        if not self._trial_left:  # a trial runs unpaced
            time.sleep(self.tick_s)

    def work(self) -> None:
        """Do what is due now without waiting: a chunk of the trial, or the queued commands and
        the physics steps that catch up with wall-clock. Called by the loop's thread or a group's."""
        if self._trial_left:
            self._trial_chunk()  # commands wait until the trial is done, as the user expects
            return
        applied = self._drain()
        if not self._playing:
            if applied:  # an idle loop publishes nothing new: the pump then redraws nothing
                self._publish()
            return
        due = self._pace.due(self._speed)
        behind = due - self.sim.time
        if behind > MAX_LAG_S * self._speed:  # CPU can't keep up: drop the backlog, not the UI
            keep = CATCH_UP_S * self._speed  # but still move on: a starved loop must not freeze
            self._dropped += behind - keep
            self._pace.anchor(self.sim.time + keep)
            behind = keep
        n = int(behind / self.dt)
        if n > 0:
            self._advance(n)
        self._achieved = self._pace.sample(self.sim.time)
        self._publish()

    def _drain(self) -> bool:
        """Apply the queued commands (within the budget); whether any was. The caller publishes."""
        end = time.perf_counter() + self.drain_budget_s
        applied = False
        while not self._trial_left:  # commands after a Run trial wait until it is done
            if time.perf_counter() > end:
                break  # the rest next turn: in a group, the other sessions are waiting
            try:
                item = self._commands.get_nowait()
            except queue.Empty:
                break
            self._apply(*item)
            applied = True
        return applied

    def _apply(self, queued_at: float, command: Callable[[], None]) -> None:
        try:
            command()
        except P.ParamError as exc:
            self._events.put(LabEvent("warning", "Not applied", str(exc)))
        except Exception as exc:
            self._fail("Command failed", f"{type(exc).__name__}: {exc}", exc)
        self.latencies_ms.append(1000.0 * (time.perf_counter() - queued_at))

    def _advance(self, n: int) -> None:
        """Up to ``n`` physics steps; stops early if the arm diverges or the controller fails."""
        # The hot path of every session (a sandbox server runs dozens through it): what cannot
        # change during the steps is held in locals — commands wait in the queue until the steps
        # are done, and an MjData attribute builds a new view on every read.
        sim, ctrl, dof = self.sim, self._ctrl, self.sim.index.dof
        step, snapshot, compute = sim.step, sim.snapshot, ctrl.compute
        qfrc = memoryview(sim.data.qfrc_applied)  # a float item written cheaper than numpy's
        program, program_t0, slider_deg = self._program, self._program_t0, self._values["target_deg"]
        if n > 0 and program.constant and slider_deg != self._target:  # the same at every step
            self._retarget(slider_deg, self._snap)
        timed_target = not program.constant
        torque, pulse_end = self._pulse
        drag_rad = self._drag_rad
        every, run, first = self.record_every, self._run_steps, self._run_steps
        snap = self._snap
        failure = None
        try:
            for _ in range(n):
                t = snap.time
                if timed_target:
                    target = program.target_at(t - program_t0, slider_deg)
                    if target != self._target:
                        self._retarget(target, snap)
                applied = torque if t < pulse_end else 0.0
                if drag_rad is not None:
                    pull = DRAG_STIFFNESS * (drag_rad - snap.angle) - DRAG_DAMPING * snap.velocity
                    applied += max(-DRAG_MAX_NM, min(DRAG_MAX_NM, pull))
                qfrc[dof] = self._torque = applied
                try:
                    u = compute(snap)
                except Exception as exc:
                    failure = exc
                    break
                if not step(u[0], u[1]):
                    failed = snapshot()
                    if failed.time > snap.time:  # the state that failed, not one MuJoCo reset to t = 0
                        self._snap = failed
                        self._record(failed)
                    self._set_playing(False, reason=sim.message)
                    self._events.put(LabEvent("error", "The arm diverged — press Reset",
                                              f"{sim.message}. The run is paused."))
                    break
                snap = self._snap = snapshot()
                run += 1
                if run % every == 0:  # rows on a 10 ms grid from the reset
                    self._record(snap)
        finally:  # counted once per call, not per step
            self._steps += run - first
            self._run_steps = run
        if failure is not None:
            self._fail("Controller failed", f"{self._controller_name}: {type(failure).__name__}: {failure}", failure)

    def _record(self, snap: Snapshot) -> None:
        sig = self._ctrl.signals() if self._signal_names else {}
        self.record.append(snap.row() + [sig.get(k, math.nan) for k in self._signal_names]
                           + [self._torque, self._target])

    def _publish(self) -> None:
        self._version += 1
        self._status = _new_status(
            snapshot=self._snap, target_deg=self._target, values=self._values,
            controller=self._controller_name, playing=self._playing, speed=self._speed,
            paused_reason=self._paused_reason, diverged=self.sim.diverged,
            trial_running=self._trial_running, whole_run=self._whole_run, program=self._program,
            pulse_active=self.sim.time < self._pulse[1], achieved_speed=self._achieved,
            lag_s=max(0.0, self._pace.due(self._speed) - self.sim.time) if self._playing else 0.0,
            dropped_s=self._dropped,
            steps=self._steps, setting=self._setting, version=self._version,
            pid_band=int(self._ctrl.signals()["band"]) if "band" in self._signal_names else -1,
            run=self.record.generation,
        )

    def _fail(self, title: str, message: str, exc: BaseException) -> None:
        traceback.print_exception(exc)
        self._trial_running = False
        self._trial_left = 0
        self._set_playing(False, reason=message)
        self._events.put(LabEvent("error", title, message + " — the run is paused; Reset to start again."))
        self._publish()

    # --- applied in the loop thread ----------------------------------------------------------------
    def _use_controller(self, name: str) -> None:
        """Switch to a new controller ``name`` and start a new run with it."""
        ctrl = make_controller(name)
        ctrl.reset(dict(self._values), self.model_path)  # before adopting it: one that fails is not kept
        self._ctrl, self._controller_name = ctrl, name
        self._restart_run()

    def _reset_run(self) -> None:
        """A new run: the controller reset, the arm at rest at the initial angle, the record and
        the step restarted."""
        self._ctrl.reset(dict(self._values), self.model_path)
        self._restart_run()

    def _restart_run(self) -> None:
        """:meth:`_reset_run` after the controller has been reset."""
        self.sim.reset(self._values["initial_deg"], self._ctrl.initial_activation())
        self._snap = self.sim.snapshot()
        self._signal_names = sorted(self._ctrl.signals())
        self._run_steps = 0
        self.record.clear(Snapshot.columns() + [f"ctrl.{k}" for k in self._signal_names]
                          + [TORQUE_COLUMN, TARGET_COLUMN])
        self._program_t0 = self.sim.time
        self._target = self._program.target_at(0.0, self._values["target_deg"])
        self._step = _Step(self.sim.time, self._values["initial_deg"], self._target)
        self._pulse = (0.0, -1.0)
        self._push = None
        self._drag_rad = None
        self._torque = 0.0
        self._paused_reason = ""
        self._whole_run = False
        self._record(self._snap)
        self._pace.anchor(self.sim.time)
        self._publish()

    def _apply_values(self, changes: dict[str, float]) -> None:
        before = self._values
        self._values = {**before, **changes}
        names = set(changes)
        try:
            self.sim.configure(plant_values(self._values))  # cheap, and always what the plant runs
        except (ArithmeticError, ValueError) as exc:  # the muscle model has no state there
            self._values = before
            self.sim.configure(plant_values(before))
            self._setting += 1  # the sliders must go back to the kept values
            told = ", ".join(f"{n}={v:g}" for n, v in changes.items())
            raise P.ParamError(f"{told} not applied, setting kept: the muscle model fails at the "
                               f"current state ({type(exc).__name__}: {exc})") from None
        if names - {"target_deg", "initial_deg"}:
            # The controller reads its parameters at reset; mid-run that restarts its internal
            # state (integrators) but keeps the arm moving where it is.
            self._ctrl.reset({**self._values, "target_deg": self._target}, self.model_path)
        target = self._program.target_at(self.sim.time - self._program_t0, self._values["target_deg"])
        if target != self._target:
            self._retarget(target, self._snap)

    def _retarget(self, target: float, snap: Snapshot) -> None:
        """A new target angle mid-run: tell the controller and start measuring a new step."""
        self._target = target
        if hasattr(self._ctrl, "set_target"):
            self._ctrl.set_target(target)
        else:
            self._ctrl.reset({**self._values, "target_deg": target}, self.model_path)
        self._step = _Step(snap.time, snap.angle_deg, target)

    def _play(self) -> None:
        if self.sim.diverged:  # nothing to continue from: start over
            self._reset_run()
        self._whole_run = False
        self._set_playing(True)

    def _set_playing(self, playing: bool, reason: str = "") -> None:
        self._playing = playing
        self._paused_reason = reason
        self._pace.anchor(self.sim.time)
        self._achieved = math.nan

    def _set_speed(self, speed: float) -> None:
        self._speed = speed
        self._pace.anchor(self.sim.time)

    def _set_program(self, program: TargetProgram) -> None:
        self._program = program
        self._program_t0 = self.sim.time

    def _start_pulse(self, torque: float, duration: float) -> None:
        self._pulse = (torque, self.sim.time + duration)
        self._push = _Push(self.sim.time, self.sim.time + duration, self._snap.angle_deg)

    def _trial(self, duration: float) -> None:
        """Reset, then simulate ``duration`` s without pacing, in chunks (see :meth:`work`)."""
        self._trial_running = True
        self._reset_run()
        self._playing = False
        self._trial_s = duration
        self._trial_left = max(1, int(round(duration / self.dt)))
        self._publish()

    def _trial_chunk(self, steps: int = TRIAL_CHUNK) -> None:
        chunk = min(steps, self._trial_left)
        self._advance(chunk)
        self._trial_left -= chunk
        if self._trial_left > 0 and not (self._stop.is_set() or self.sim.diverged or self._paused_reason):
            self._publish()
            return
        self._trial_left = 0
        if self._run_steps % self.record_every:  # the trial's last state, off the 10 ms grid
            self._record(self._snap)
        self._trial_running = False
        self._whole_run = True
        self._set_playing(False, reason=self._paused_reason)
        if not self.sim.diverged and not self._paused_reason:
            self._events.put(LabEvent("info", "Trial done", f"{self._trial_s:g} s simulated; curves show the whole trial."))
        self._publish()


DRAIN_BUDGET_S = 0.005  # a grouped loop's commands per turn: a slider storm stalls no other session


class LoopGroup:
    """One thread stepping many loops in turn (sandbox mode: a session per browser tab).

    Measured on 2 cores (python -m armlab.harness.load): 16 loops on threads of their own cost
    0.66–1.03 cores for the wake-ups and GIL hand-offs alone, the same 16 stepped by one thread
    0.26–0.38 cores — about what the physics itself needs. A trial in one session runs a chunk
    per turn, so the others keep real time meanwhile.
    """

    def __init__(self, tick_s: float = 0.005, thread: bool = True):
        """``thread=False``: no thread of its own; the owner calls :meth:`turn` (the loop process)."""
        self.tick_s = tick_s
        self._loops: list[LabLoop] = []
        self._lock = threading.Lock()  # held while a loop is stepped: remove() waits for it
        self._stop = threading.Event()
        self._thread = None
        if thread:
            self._thread = threading.Thread(target=self._run, name="armlab-sim-group", daemon=True)
            self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() if self._thread is not None else not self._stop.is_set()

    def __len__(self) -> int:
        return len(self._loops)

    def add(self, loop: LabLoop) -> None:
        loop.drain_budget_s = DRAIN_BUDGET_S
        with self._lock:
            self._loops.append(loop)

    def remove(self, loop: LabLoop) -> None:
        with self._lock:
            if loop in self._loops:
                self._loops.remove(loop)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        while not self._stop.is_set():
            busy = self.turn()
            self._stop.wait(0.0 if busy else self.tick_s)

    def turn(self) -> bool:
        """Step every loop once (what is due); whether one is busy with a trial (no rest then)."""
        busy = False
        for loop in list(self._loops):
            with self._lock:
                if loop not in self._loops:
                    continue  # removed meanwhile
                try:
                    loop.work()
                except Exception as exc:  # that session pauses with the reason; the rest run on
                    loop._fail("Simulation error", f"{type(exc).__name__}: {exc}", exc)
                busy = busy or bool(loop._trial_left)
            if self._thread is not None:  # no other thread to let in where the owner turns it
                time.sleep(0)  # let GUI callbacks and the pump in between sessions
        return busy
