"""Controllers across a batch of arms, and a batched trial.

Every controller in ``armlab.controllers`` is vectorised: its math runs across the batch in a
few numpy operations per step, with per-arm parameters and state taken from the scalar
controllers after their reset, and the same operations in the same order as the scalar code,
so the results agree to rounding. A controller class without a batched twin (a subclass, a new
controller) runs as one scalar instance per arm fed with per-arm snapshots — slower, but the
same code as a single trial.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .batch import BatchSim
from .controllers import make_controller
from .controllers.constant import ConstantController
from .controllers.epc import EpcController
from .controllers.fepc import FepcController, FepcGscController
from .controllers.gsc import EpcGscController
from .controllers.schemes import FepcFreezeGsc, FepcThenGsc
from .metrics import response_metrics
from .muscle import MIN_ACTIVATION
from .plant import plant_values
from .sim import Snapshot


def _clip(u: np.ndarray) -> np.ndarray:
    return np.clip(u, MIN_ACTIVATION, 1.0)


class _Feedforward:
    """Output fixed per arm for the whole trial (constant, EPC)."""

    def __init__(self, ctrls):
        self.u = np.array([c.compute(None) for c in ctrls], dtype=float)

    def compute(self, sim: BatchSim) -> np.ndarray:
        return self.u


class _Fepc:
    """u = clip(a* + k_l·(l̃ − l̃*) + k_v·ṽ, 0.01, 1) for every arm and muscle at once."""

    def __init__(self, ctrls):
        self.ff = np.array([c.feedforward for c in ctrls], dtype=float)
        self.ref = np.array([c.length_ref for c in ctrls], dtype=float)
        self.k_l = np.array([[c.k_l] for c in ctrls], dtype=float)
        self.k_v = np.array([[c.k_v] for c in ctrls], dtype=float)

    def reflex(self, sim: BatchSim) -> np.ndarray:
        """FEPC's additions to the feedforward (N, 2), as ``FepcController.feedback``."""
        ln = sim.lm / sim.muscles.l0
        vn = sim.eval[1] / sim.muscles.vmax_ms
        return self.k_l * (ln - self.ref) + self.k_v * vn

    def compute(self, sim: BatchSim) -> np.ndarray:
        # a* + (reflex), not (a* + k_l·Δl̃) + k_v·ṽ: the scalar code's association, to the bit
        return _clip(self.ff + self.reflex(sim))


class _Pid:
    """``GainScheduledPid`` and its ``PidClock`` across the batch; state arrays are (N,).

    Gains are stored pre-multiplied by the global gain per band, (N, 3) in band order
    small, medium, large, because the scalar code evaluates G·Kp before multiplying by e.
    """

    def __init__(self, ctrls):
        scheds = [c.schedule for c in ctrls]

        def per_arm(attr: str) -> np.ndarray:
            return np.array([getattr(s, attr) for s in scheds], dtype=float)

        def per_band(gain: str) -> np.ndarray:
            return np.array([[s.global_gain * getattr(g, gain) for g in s.gains] for s in scheds], dtype=float)

        self.large, self.small = per_arm("threshold_large_deg"), per_arm("threshold_small_deg")  # deg
        self.gate, self.units = per_arm("gate_deg"), per_arm("error_units_per_rad")  # deg, 1/rad
        self.g_kp, self.g_ki, self.g_kd = per_band("kp"), per_band("ki"), per_band("kd")
        self.lo = np.array([c.pid.i_bounds[0] for c in ctrls], dtype=float)
        self.hi = np.array([c.pid.i_bounds[1] for c in ctrls], dtype=float)
        self.target = np.array([c.clock.target for c in ctrls], dtype=float)  # rad
        # one clock for all: every arm of a batch sees the same time
        self.last_time = ctrls[0].clock.last_time
        self.integral = np.array([c.pid.integral for c in ctrls], dtype=float)
        self.p = np.array([c.pid.p for c in ctrls], dtype=float)
        self.d = np.array([c.pid.d for c in ctrls], dtype=float)
        self.band = np.array([c.pid.band for c in ctrls], dtype=int)
        self.gate_open = np.array([c.pid.gate_open for c in ctrls], dtype=bool)
        self._rows = np.arange(len(ctrls))

    def clock(self, sim: BatchSim) -> tuple[np.ndarray, np.ndarray, float]:
        """Error e (N,) rad, its rate −q̇ (N,) rad/s, and the time since the last call (s)."""
        t = sim.time
        dt = 0.0 if self.last_time is None else max(0.0, t - self.last_time)
        self.last_time = t
        return self.target - sim.angle, -sim.velocity, dt

    def update(self, e: np.ndarray, e_dot: np.ndarray, dt: float, on: np.ndarray | None = None) -> np.ndarray:
        """Correction (N,) activation; arms outside ``on`` (N,) bool neither change state nor
        correct, as a scalar PID that is not called that step."""
        abs_deg = np.abs(np.degrees(e))
        gate = abs_deg <= self.gate
        band = np.where(gate, np.where(abs_deg > self.large, 3, np.where(abs_deg > self.small, 2, 1)), 0)
        j = self._rows, np.maximum(band - 1, 0)
        e_u = e * self.units
        p = np.where(gate, self.g_kp[j] * e_u, 0.0)
        d = np.where(gate, self.g_kd[j] * e_dot * self.units, 0.0)
        acc = np.clip(self.integral + self.g_ki[j] * e_u * dt, self.lo, self.hi)
        if on is None:
            self.band, self.gate_open, self.p, self.d = band, gate, p, d
        else:
            self.band = np.where(on, band, self.band)
            self.gate_open = np.where(on, gate, self.gate_open)
            self.p, self.d = np.where(on, p, self.p), np.where(on, d, self.d)
            gate = gate & on
        self.integral = np.where(gate, acc, self.integral)  # a shut gate holds the integrator
        return np.where(gate, p + self.integral + d, 0.0)

    def signals(self) -> dict[str, np.ndarray]:
        """The scalar PID's signals, each (N,)."""
        return {"band": self.band.astype(float), "gate_open": self.gate_open.astype(float),
                "p": self.p.copy(), "i": self.integral.copy(), "d": self.d.copy()}


class _EpcGsc:
    """EPC on both muscles plus the gated GSC on the flexor (``epc-gsc``)."""

    def __init__(self, ctrls):
        self.ff = np.array([c.feedforward for c in ctrls], dtype=float)
        self.pid = _Pid(ctrls)

    def compute(self, sim: BatchSim) -> np.ndarray:
        corr = self.pid.update(*self.pid.clock(sim))
        u = self.ff.copy()
        u[:, 0] = _clip(self.ff[:, 0] + corr)
        return u

    def signals(self) -> dict[str, np.ndarray]:
        return self.pid.signals()


class _FepcGsc(_Fepc):
    """FEPC's reflex on both muscles and the gated GSC on the flexor, at once (``fepc-gsc``)."""

    def __init__(self, ctrls):
        super().__init__(ctrls)
        self.pid = _Pid(ctrls)

    def compute(self, sim: BatchSim) -> np.ndarray:
        corr = self.pid.update(*self.pid.clock(sim))
        u = self.ff + self.reflex(sim)
        u[:, 0] += corr
        return _clip(u)

    def signals(self) -> dict[str, np.ndarray]:
        return self.pid.signals()


class _Segmented(_Fepc):
    """FEPC until an arm's switch condition holds, then GSC; each arm switches on its own.

    ``segment`` (N,) int is 0 before the switch and 1 after, ``switch_time`` (N,) s is NaN
    before, as the scalar schemes' signals."""

    def __init__(self, ctrls):
        super().__init__(ctrls)
        self.pid = _Pid(ctrls)
        self.segment = np.array([c.segment for c in ctrls], dtype=int)
        self.switch_time = np.array([c.switch_time for c in ctrls], dtype=float)

    def _switch(self, now: np.ndarray, t: float) -> None:
        self.segment = np.where(now, 1, self.segment)
        self.switch_time = np.where(now, t, self.switch_time)

    def signals(self) -> dict[str, np.ndarray]:
        return {**self.pid.signals(), "segment": self.segment.astype(float),
                "switch_time": self.switch_time.copy()}


class _FreezeGsc(_Segmented):
    """Scheme 1 (``fepc-freeze-gsc``): FEPC until |e| < e_fix, then a* + gated GSC on the
    flexor and a_ant on the extensor."""

    def __init__(self, ctrls):
        super().__init__(ctrls)
        self.e_fix = np.array([c.e_fix for c in ctrls], dtype=float)  # rad

    def compute(self, sim: BatchSim) -> np.ndarray:
        e, e_dot, dt = self.pid.clock(sim)
        self._switch((self.segment == 0) & (np.abs(e) < self.e_fix), sim.time)
        gsc = self.segment == 1
        corr = self.pid.update(e, e_dot, dt, gsc)
        fepc = _clip(self.ff + self.reflex(sim))
        frozen = self.ff.copy()  # the extensor gets a_ant unclipped, as the scalar scheme
        frozen[:, 0] = _clip(self.ff[:, 0] + corr)
        return np.where(gsc[:, None], frozen, fepc)


class _ThenGsc(_Segmented):
    """Scheme 2 (``fepc-then-gsc``): FEPC until the joint has been still (|q̇| < still speed
    for the still time, after it first moved), then gated GSC on top of the live FEPC."""

    def __init__(self, ctrls):
        super().__init__(ctrls)
        self.still_speed = np.array([c.still_speed for c in ctrls], dtype=float)  # rad/s
        self.still_time = np.array([c.still_time for c in ctrls], dtype=float)  # s
        self.still_since = np.array([math.nan if c.still_since is None else c.still_since
                                     for c in ctrls], dtype=float)  # s, NaN = not still
        self.moved = np.array([c.moved for c in ctrls], dtype=bool)

    def compute(self, sim: BatchSim) -> np.ndarray:
        e, e_dot, dt = self.pid.clock(sim)
        t, waiting = sim.time, self.segment == 0
        fast = np.abs(sim.velocity) >= self.still_speed
        moving = waiting & fast
        self.moved |= moving
        self.still_since[moving] = math.nan
        # still before the muscles have pulled is not "settled": only arms that moved count
        still = waiting & ~fast & self.moved
        self.still_since[still & np.isnan(self.still_since)] = t
        self._switch(still & (t - self.still_since >= self.still_time), t)
        gsc = self.segment == 1
        u = self.ff + self.reflex(sim)
        u[:, 0] += self.pid.update(e, e_dot, dt, gsc)  # + 0.0 where GSC is off
        return _clip(u)


# exact classes: a subclass may compute differently, so it falls back to _PerArm
_BATCHED = {
    ConstantController: _Feedforward,
    EpcController: _Feedforward,
    FepcController: _Fepc,
    EpcGscController: _EpcGsc,
    FepcGscController: _FepcGsc,
    FepcFreezeGsc: _FreezeGsc,
    FepcThenGsc: _ThenGsc,
}
VECTORISED = {cls.name for cls in _BATCHED}


class _PerArm:
    """Scalar controllers, one per arm, fed with snapshots built from the batch arrays."""

    def __init__(self, ctrls):
        self.ctrls = ctrls

    def compute(self, sim: BatchSim) -> np.ndarray:
        return np.array([c.compute(s) for c, s in zip(self.ctrls, batch_snapshots(sim))], dtype=float)


def batch_snapshots(sim: BatchSim) -> list[Snapshot]:
    """A :class:`Snapshot` per arm, equal to what ``ArmSim.snapshot`` gives for the same state."""
    force, vel, penn, lt = (x.tolist() for x in sim.eval[:4])
    lm, act, u = sim.lm.tolist(), sim.act.tolist(), sim.u.tolist()
    l0, vmax = sim.muscles.l0.tolist(), sim.muscles.vmax_ms.tolist()
    lmt = sim.lmt.tolist()
    q, qd = sim.angle.tolist(), sim.velocity.tolist()
    arms = sim.moment_arms().tolist()
    out = []
    for i in range(sim.n):
        out.append(Snapshot(
            time=sim.time, angle=q[i], velocity=qd[i], excitation=tuple(u[i]),
            activation=tuple(act[i]), fiber_length=tuple(lm[i]),
            fiber_length_norm=(lm[i][0] / l0[i][0], lm[i][1] / l0[i][1]),
            fiber_velocity=tuple(vel[i]),
            fiber_velocity_norm=(vel[i][0] / vmax[i][0], vel[i][1] / vmax[i][1]),
            pennation=tuple(penn[i]), tendon_length=tuple(lt[i]), musculotendon_length=tuple(lmt[i]),
            tendon_force=tuple(force[i]), moment_arm=tuple(arms[i]),
        ))
    return out


def batch_controller(name: str, values: list[dict[str, float]], model_path=None):
    ctrls = []
    for v in values:
        c = make_controller(name)
        c.reset(v, model_path)
        ctrls.append(c)
    batched = _BATCHED.get(type(ctrls[0]), _PerArm)
    return batched(ctrls), ctrls


def run_batch(values: list[dict[str, float]], controller: str, duration_s: float,
              model_path: str | Path | None = None, physics_dt: float | None = None) -> dict:
    """Run one trial per entry of ``values`` together. Returns time (T,), angle_deg (T, N),
    diverged (N,), messages, and the metrics of each arm (a list of dicts). ``physics_dt`` (s)
    overrides the model's timestep; the controllers still run every 1 ms."""
    sim = BatchSim([plant_values(v) for v in values], model_path, physics_dt)
    ctrl, scalar = batch_controller(controller, values, model_path)
    init = [c.initial_activation() for c in scalar]
    act = None if all(a is None for a in init) else np.array(
        [a if a is not None else (0.01, 0.01) for a in init], dtype=float)
    sim.reset(np.array([v["initial_deg"] for v in values]), act)
    steps = int(round(duration_s / sim.dt))
    time = np.empty(steps + 1)
    angle = np.empty((steps + 1, sim.n))
    time[0], angle[0] = 0.0, sim.angle
    last = steps
    end = np.full(sim.n, steps)  # a diverged arm's record ends where it failed
    for k in range(1, steps + 1):
        sim.step(ctrl.compute(sim))
        time[k], angle[k] = sim.time, sim.angle
        if sim.diverged.any():
            end[sim.diverged & (end == steps)] = k - 1
            if sim.diverged.all():
                last = k
                break
    time, angle = time[: last + 1], np.degrees(angle[: last + 1])
    metrics = [response_metrics(time[: end[i] + 1], angle[: end[i] + 1, i], v["target_deg"],
                                v["initial_deg"], sim.diverged[i]) for i, v in enumerate(values)]
    return {"time": time, "angle_deg": angle, "diverged": sim.diverged.copy(),
            "messages": list(sim.message), "metrics": metrics}
