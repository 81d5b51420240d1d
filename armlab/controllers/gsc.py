"""GSC: the paper's gain-scheduled PID on the agonist, on top of EPC (DESIGN §3, Table 1).

    u_flexor = clip(a* + G·(Kp·e + ∫Ki·e dt + Kd·ė), 0.01, 1),   e = q* − q in micro-radians

(Kp, Ki, Kd) come from the band of |e| (large > 5° ≥ medium > 1° ≥ small). G = 1.2e-7 per
micro-radian is 0.12 activation per radian at Kp = 1; read per degree it would do nothing.

The gate (``gsc.gate_mode``) says when the PID, integrator included, acts. ``settle`` (the
default, DESIGN §3): EPC drives the transient; the PID engages once the arm approaches EPC's
steady state — the joint has been still after moving, or |e| ≤ ``gsc.gate_deg``, whichever comes
first — and stays engaged, in whichever band |e| picks, until the target changes. ``error``: only
while |e| ≤ gate_deg (the first reading, kept for comparison: Table 1's large band and any
predictor error beyond the gate are then never corrected). ``ungated``: from t = 0. While the
gate is shut the PID's output is zero and the integrator holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..muscle import MIN_ACTIVATION
from ..params import GATE_MODES, ParamError
from .epc import EpcController

BANDS = ("small", "medium", "large")  # signal `band` is 1, 2, 3 in this order; 0 = PID not acting
SETTLE, ERROR_ONLY, UNGATED = (GATE_MODES.index(m) for m in ("settle", "error", "ungated"))


@dataclass(frozen=True)
class PidGains:
    kp: float
    ki: float  # 1/s
    kd: float  # s


@dataclass(frozen=True)
class Schedule:
    """Table 1 as parameters: band thresholds (deg), gains per band, global gain, and the gate."""

    threshold_large_deg: float
    threshold_small_deg: float
    gains: tuple[PidGains, PidGains, PidGains]  # (small, medium, large)
    global_gain: float  # activation per error unit
    gate_deg: float
    error_units_per_rad: float  # 1e6 = micro-radians: the reading under which Table 1 works
    gate_mode: int  # index into params.GATE_MODES
    still_rad_s: float  # the gate's "still": |q̇| below this ...
    still_time_s: float  # ... for this long, after having moved

    @classmethod
    def from_values(cls, values: dict[str, float]) -> "Schedule":
        gains = tuple(
            PidGains(values[f"gsc.{b}.kp"], values[f"gsc.{b}.ki"], values[f"gsc.{b}.kd"]) for b in BANDS
        )
        large, small = values["gsc.threshold_large_deg"], values["gsc.threshold_small_deg"]
        if small > large:  # the medium band would never run
            raise ParamError(f"gsc.threshold_small_deg={small:g} is above gsc.threshold_large_deg={large:g}; "
                             "the small-error threshold must not exceed the large one")
        return cls(
            threshold_large_deg=large,
            threshold_small_deg=small,
            gains=gains,  # type: ignore[arg-type]
            global_gain=values["gsc.global_gain"],
            gate_deg=values["gsc.gate_deg"],
            error_units_per_rad=values["gsc.error_units_per_rad"],
            gate_mode=int(values["gsc.gate_mode"]),
            still_rad_s=math.radians(values["gsc.still_deg_s"]),
            still_time_s=values["gsc.still_time_s"],
        )

    def band(self, abs_error_deg: float) -> int:
        """1 = small, 2 = medium, 3 = large."""
        if abs_error_deg > self.threshold_large_deg:
            return 3
        return 2 if abs_error_deg > self.threshold_small_deg else 1


class StillDetector:
    """"Still after moving": |q̇| < speed held for ``hold_s``, counted only once the joint has
    moved at ≥ speed since :meth:`rearm` — an arm at rest before its muscles pull (t = 0, or
    the moment a new target is set) has not settled anywhere yet. An arm whose drive never
    breaks friction therefore never counts as still; the gate's |e| rule still applies to it."""

    def __init__(self, speed_rad_s: float, hold_s: float):
        self.speed, self.hold = speed_rad_s, hold_s
        self.rearm()

    def rearm(self) -> None:
        self.moved = False
        self.still_since: float | None = None

    def update(self, velocity: float, time: float) -> bool:
        """Whether the joint, at ``velocity`` (rad/s) at ``time`` (s), has been still long enough."""
        if abs(velocity) >= self.speed:
            self.moved, self.still_since = True, None
            return False
        if not self.moved:
            return False
        if self.still_since is None:
            self.still_since = time
        return time - self.still_since >= self.hold


class PidGate:
    """Whether the PID acts, by ``Schedule.gate_mode`` (module docstring); watches the joint on
    every step, also while a scheme has not handed over to the PID yet."""

    def __init__(self, schedule: Schedule):
        self.mode, self.gate_deg = schedule.gate_mode, schedule.gate_deg
        self.still = StillDetector(schedule.still_rad_s, schedule.still_time_s)
        self.rearm()

    def rearm(self) -> None:
        """A new step: shut until the arm approaches its steady state again (ungated: open)."""
        self.still.rearm()
        self.open = self.mode == UNGATED

    def update(self, error_rad: float, velocity: float, time: float) -> bool:
        if self.open and self.mode == SETTLE:
            # engaged until rearm(), which also restarts the detector: nothing reads it before
            return True
        still = self.still.update(velocity, time)
        near = abs(math.degrees(error_rad)) <= self.gate_deg
        if self.mode == ERROR_ONLY:
            self.open = near
        elif self.mode == SETTLE:
            self.open = self.open or near or still
        return self.open


class GainScheduledPid:
    """The correction G·(P + I + D) added to a feedforward activation; stateful (integrator)."""

    def __init__(self, schedule: Schedule, feedforward: float):
        self.schedule = schedule
        # (G·Kp, G·Ki, G·Kd) per band: each term's leading product, formed once (the same floats
        # as G·K·e evaluated left to right every step)
        self.band_gains = tuple((schedule.global_gain * g.kp, schedule.global_gain * g.ki,
                                 schedule.global_gain * g.kd) for g in schedule.gains)
        self.gate = PidGate(schedule)
        self.set_feedforward(feedforward)
        self.reset()

    def set_feedforward(self, feedforward: float) -> None:
        """Anti-windup: the integral alone never pushes the output past [0.01, 1]."""
        self.i_bounds = (MIN_ACTIVATION - feedforward, 1.0 - feedforward)
        if hasattr(self, "integral"):
            self.integral = min(self.i_bounds[1], max(self.i_bounds[0], self.integral))

    def reset(self) -> None:
        self.integral = 0.0  # activation; accumulates G·Ki·e·dt so a band switch does not jump
        self.p = self.d = self.output = 0.0
        self.band = 0
        self.gate.rearm()

    def update(self, error_rad: float, error_rate: float, dt: float) -> float:
        """Correction (activation) for error e (rad) and its rate ė (rad/s) over the last dt (s),
        if the gate (updated before, see :meth:`PidGate.update`) is open; else 0."""
        s = self.schedule
        if not self.gate.open:
            self.band, self.p, self.d, self.output = 0, 0.0, 0.0, 0.0
            return 0.0
        self.band = band = s.band(abs(math.degrees(error_rad)))
        gkp, gki, gkd = self.band_gains[band - 1]
        units = s.error_units_per_rad
        e_u = error_rad * units
        self.p = gkp * e_u
        self.d = gkd * error_rate * units
        lo, hi = self.i_bounds
        self.integral = min(hi, max(lo, self.integral + gki * e_u * dt))
        self.output = self.p + self.integral + self.d
        return self.output

    def signals(self) -> dict[str, float]:
        """band: 1–3 while the PID acts, 0 when not; gate_open: the gate's state (a scheme may not
        use the PID yet); pid: the correction added to the flexor this step (before clipping)."""
        return {
            "band": float(self.band),
            "gate_open": float(self.gate.open),
            "p": self.p,
            "i": self.integral,
            "d": self.d,
            "pid": self.output,
        }


def clip_activation(u: float) -> float:
    return MIN_ACTIVATION if u < MIN_ACTIVATION else 1.0 if u > 1.0 else u


class PidClock:
    """Error, error rate and time step from successive snapshots (target fixed)."""

    def __init__(self, target_rad: float):
        self.target = target_rad
        self.last_time: float | None = None

    def __call__(self, snap) -> tuple[float, float, float]:
        # a clock that jumps back (the arm was reset under a live controller) integrates nothing
        dt = 0.0 if self.last_time is None else max(0.0, snap.time - self.last_time)
        self.last_time = snap.time
        # derivative on the measurement: with a fixed target ė = −q̇, and no kick at t = 0
        return self.target - snap.angle, -snap.velocity, dt


class GscMixin:
    """The gated GSC on the flexor, for every controller that adds it to EPC or FEPC: built at
    reset, moved with the target, its signals added. Put it before the EPC base class, whose
    ``target`` and ``feedforward`` it reads."""

    def reset(self, values, model_path=None):
        super().reset(values, model_path)
        self.schedule = Schedule.from_values(values)
        self.pid = GainScheduledPid(self.schedule, self.feedforward[0])
        self.clock = PidClock(self.target)

    def observe(self, snap) -> tuple[float, float, float]:
        """Error (rad), error rate (rad/s) and dt (s) of this step; the gate watches the joint."""
        e, e_dot, dt = self.clock(snap)
        self.pid.gate.update(e, snap.velocity, snap.time)
        return e, e_dot, dt

    def set_target(self, target_deg):
        """New feedforward for the new target, and the gate re-armed: EPC drives the new step.
        The integrator keeps what it has learnt of the model's error (held while the gate is
        shut), so it starts from there once the arm settles again."""
        super().set_target(target_deg)
        self.clock.target = self.target
        self.pid.set_feedforward(self.feedforward[0])
        self.pid.gate.rearm()

    def signals(self):
        return {**super().signals(), **self.pid.signals()}


class EpcGscController(GscMixin, EpcController):
    """EPC feedforward on both muscles plus the gated, gain-scheduled PID on the flexor."""

    name = "epc-gsc"
    groups = ("activation", "model_error", "gsc")
    summary = "EPC + gain-scheduled PID (Table 1), engaged once the arm settles or is near the target"

    def compute(self, snap):
        e, e_dot, dt = self.observe(snap)
        a_star, a_ant = self.feedforward
        return clip_activation(a_star + self.pid.update(e, e_dot, dt)), a_ant
