"""One arm: the MuJoCo skeleton driven by two Thelen muscles.

``step`` advances one control period (1 ms: the controllers run at 1 kHz whatever the
physics step) in ``substeps`` physics steps of the model's timestep, the excitations held.
Each physics step follows :mod:`armlab.stepping`; the muscles are evaluated once at the new
state and cached, for the snapshot and for the next step's forces alike.
"""

from __future__ import annotations

import math
from typing import NamedTuple
from pathlib import Path

import mujoco

from . import params as P
from .muscle import MIN_ACTIVATION, MuscleEval
from .plant import MUSCLES, ModelError, apply_plant_params, load_model, moment_arms, moment_arms_of, muscle_models
from .stepping import advance_activation, advance_fiber_length

# An angle this far past the joint's range means the soft limit gave way, not contact.
RANGE_MARGIN_RAD = math.radians(2.0)
CONTROL_PERIOD_S = 0.001  # the controllers' period (1 kHz) and the recorded rows' spacing


def physics_substeps(model: mujoco.MjModel, physics_dt: float | None, where: object = "model") -> int:
    """Physics steps per control period; sets ``model.opt.timestep`` to ``physics_dt`` if given.

    The timestep must divide the 1 ms control period (1, 0.5, 0.25, 0.1, 0.05 ms, ...).
    """
    if physics_dt is not None:
        model.opt.timestep = physics_dt
    dt = float(model.opt.timestep)
    n = round(CONTROL_PERIOD_S / dt) if dt > 0 else 0
    if n < 1 or abs(n * dt - CONTROL_PERIOD_S) > 1e-12:
        raise ModelError(f"{where}: timestep {dt * 1e3:g} ms must divide the controllers' 1 ms period "
                         "(e.g. 1, 0.5, 0.25, 0.1 or 0.05 ms)")
    return n


class Snapshot(NamedTuple):
    """The arm at one instant. Pairs are (flexor, extensor); SI units unless the name says.

    A NamedTuple rather than a frozen dataclass: one is built every 1 ms step and this is
    several times cheaper to construct.
    """

    time: float
    angle: float
    velocity: float
    excitation: tuple[float, float]
    activation: tuple[float, float]
    fiber_length: tuple[float, float]
    fiber_length_norm: tuple[float, float]
    fiber_velocity: tuple[float, float]
    fiber_velocity_norm: tuple[float, float]
    pennation: tuple[float, float]
    tendon_length: tuple[float, float]
    musculotendon_length: tuple[float, float]
    tendon_force: tuple[float, float]
    moment_arm: tuple[float, float]

    @property
    def angle_deg(self) -> float:
        return math.degrees(self.angle)

    @classmethod
    def columns(cls) -> list[str]:
        """Flat column names, e.g. ``time``, ``activation.flexor`` — the CSV header."""
        out = []
        for name in cls._fields:
            out += [f"{name}.{m}" for m in MUSCLES] if name in _PAIRS else [name]
        return out

    @classmethod
    def units(cls) -> list[str]:
        return [SNAPSHOT_UNITS[c.split(".")[0]] for c in cls.columns()]

    def row(self) -> list[float]:
        """The values under :meth:`columns`: three scalars, then the pairs flattened."""
        t, q, v, *pairs = self
        out = [t, q, v]
        for pair in pairs:
            out += pair
        return out


SNAPSHOT_UNITS = {
    "time": "s", "angle": "rad", "velocity": "rad/s", "excitation": "-", "activation": "-",
    "fiber_length": "m", "fiber_length_norm": "L0", "fiber_velocity": "m/s",
    "fiber_velocity_norm": "Vmax*L0", "pennation": "rad", "tendon_length": "m",
    "musculotendon_length": "m", "tendon_force": "N", "moment_arm": "m",
}
_PAIRS = frozenset(Snapshot._fields[3:])
_new_snapshot = tuple.__new__  # Snapshot from a tuple of its fields in order, without the keywords


class ArmSim:
    """The elbow plant with its two muscles. Owns one ``MjModel``/``MjData``; not thread-safe."""

    def __init__(self, values: dict[str, float] | None = None, model_path: str | Path | None = None,
                 physics_dt: float | None = None):
        """``physics_dt`` (s) overrides the model's timestep, e.g. for a run's fine-step limit."""
        self.model, self.index = load_model(model_path)
        self.substeps = physics_substeps(self.model, physics_dt, model_path or "models/elbow.xml")
        self.data = mujoco.MjData(self.model)
        self.physics_dt = float(self.model.opt.timestep)
        self.dt = CONTROL_PERIOD_S  # one step() call
        # Views into MjData stay valid for its lifetime; fetching them per step costs more. Held
        # as memoryviews: an item is read as a Python float (written from one) at about a third
        # of numpy's cost per item, and the hot path reads or writes eleven a step.
        d = self.data
        self._ctrl, self._qpos, self._qvel, self._ten, self._ten_j = (
            memoryview(a) for a in (d.ctrl, d.qpos, d.qvel, d.ten_length, d.ten_J))
        self._q_id, self._dof_id = self.index.qpos, self.index.dof
        lo, hi = self.index.range_rad
        self._q_min, self._q_max = lo - RANGE_MARGIN_RAD, hi + RANGE_MARGIN_RAD  # past these: diverged
        self.diverged = False
        self.message = ""
        self.configure(values or P.defaults())
        self.reset()

    # --- configuration -----------------------------------------------------------------------
    def configure(self, values: dict[str, float]) -> None:
        """Apply plant and muscle parameters; the state is kept (call reset for a new trial)."""
        self.values = dict(values)
        apply_plant_params(self.model, self.index, self.values)
        old = getattr(self, "muscles", None)
        self.muscles = muscle_models(self.values)
        self._tendon_ids = self.index.tendons
        self._act_ids = self.index.actuators
        if hasattr(self, "lm"):  # mid-run change: keep the state, recompute what depends on it
            mujoco.mj_forward(self.model, self.data)
            try:
                for i, (m, lmt) in enumerate(zip(self.muscles, self._lmt())):
                    # A fiber of another muscle's length means nothing to this one (16 L0 after
                    # L0 drops to 1 cm): a changed muscle starts from rest at the current pose.
                    if old is None or m.params != old[i].params:
                        self.lm[i] = m.static_fiber_length(self.act[i], lmt)
                self._evaluate()
            except (OverflowError, ValueError, ZeroDivisionError) as exc:
                self._diverge(f"muscle model failed with the new parameters: {exc}")

    # --- trial ---------------------------------------------------------------------------------
    def reset(self, initial_deg: float | None = None, activation: tuple[float, float] | None = None) -> None:
        """Put the arm at rest at ``initial_deg`` with each fiber in static equilibrium."""
        if initial_deg is None:
            initial_deg = self.values.get("initial_deg", 0.0)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.index.qpos] = math.radians(initial_deg)
        mujoco.mj_forward(self.model, self.data)
        a = activation or (MIN_ACTIVATION, MIN_ACTIVATION)
        self.act = [max(MIN_ACTIVATION, min(1.0, x)) for x in a]
        lmt = self._lmt_now = self._lmt()
        self.u = list(self.act)
        self.diverged = False
        self.message = ""
        try:
            self.lm = [m.static_fiber_length(ai, l) for m, ai, l in zip(self.muscles, self.act, lmt)]
            self._evaluate()
        except (OverflowError, ValueError, ZeroDivisionError) as exc:
            self.lm = [m.min_fiber_length for m in self.muscles]
            self._eval_f = self._eval_e = MuscleEval(*(math.nan,) * len(MuscleEval._fields))
            self._diverge(f"muscle model cannot start from rest here: {exc}")

    def _lmt(self) -> tuple[float, float]:
        # float(): numpy scalars would slow every later scalar operation on them
        tl = self.data.ten_length
        return float(tl[self._tendon_ids[0]]), float(tl[self._tendon_ids[1]])

    def _evaluate(self) -> None:
        lf, le = self._lmt_now = self._lmt()
        mf, me = self.muscles
        self._eval_f = mf.evaluate(self.act[0], self.lm[0], lf)
        self._eval_e = me.evaluate(self.act[1], self.lm[1], le)

    def step(self, u_flexor: float, u_extensor: float) -> bool:
        """Advance one control period with these excitations (clipped to [0, 1]). False once diverged."""
        if self.diverged:
            return False
        if u_flexor - u_flexor != 0.0 or u_extensor - u_extensor != 0.0:  # NaN or ±inf
            return self._diverge(f"a controller returned a non-finite excitation ({u_flexor}, {u_extensor})")
        u_f = 0.0 if u_flexor < 0.0 else 1.0 if u_flexor > 1.0 else u_flexor
        u_e = 0.0 if u_extensor < 0.0 else 1.0 if u_extensor > 1.0 else u_extensor
        self.u[0] = u_f
        self.u[1] = u_e
        if self.substeps == 1:  # the default: no loop in the hot path
            return self._physics_step(u_f, u_e)
        for _ in range(self.substeps):
            if not self._physics_step(u_f, u_e):
                return False
        return True

    def _physics_step(self, u_f: float, u_e: float) -> bool:
        """One physics step in the order of :mod:`armlab.stepping`."""
        # Hot path: views and constants held in locals; attribute lookups on MjData build views.
        model, data, dt = self.model, self.data, self.physics_dt
        ef, ee = self._eval_f, self._eval_e
        t_before = data.time
        ctrl, ten, (tf, te) = self._ctrl, self._ten, self._tendon_ids
        lmt_f, lmt_e = self._lmt_now  # the lMT the cached evaluations were made at
        ctrl[self._act_ids[0]] = ef[0]
        ctrl[self._act_ids[1]] = ee[0]
        mujoco.mj_step2(model, data)
        mujoco.mj_step1(model, data)
        if data.time <= t_before:  # MuJoCo resets the data, silently but for a warning, on a bad state
            return self._diverge(f"MuJoCo found a non-finite or huge state at t={t_before:.3f} s and reset it")
        mf, me = self.muscles
        act, lm = self.act, self.lm
        new_f, new_e = ten[tf], ten[te]
        try:
            af = advance_activation(u_f, act[0], mf.tau_act, mf.tau_deact, dt)
            ae = advance_activation(u_e, act[1], me.tau_act, me.tau_deact, dt)
            lf = advance_fiber_length(lm[0], ef, new_f - lmt_f, af - act[0], mf.min_fiber_length, dt)
            le = advance_fiber_length(lm[1], ee, new_e - lmt_e, ae - act[1], me.min_fiber_length, dt)
            act[0], act[1], lm[0], lm[1] = af, ae, lf, le
            self._lmt_now = new_f, new_e
            ef = self._eval_f = mf.evaluate(af, lf, new_f)
            ee = self._eval_e = me.evaluate(ae, le, new_e)
        except (OverflowError, ValueError, ZeroDivisionError) as exc:
            return self._diverge(f"muscle model failed: {exc}")
        check = lf + le + ef[0] + ee[0] + ef[1] + ee[1]
        if check - check != 0.0:  # NaN or infinity somewhere in the muscle state
            return self._diverge(f"non-finite muscle state at t={data.time:.3f} s")
        q = self._qpos[self._q_id]
        if q < self._q_min or q > self._q_max:
            lo, hi = self.index.range_rad
            return self._diverge(
                f"elbow at {math.degrees(q):.1f} deg left its range "
                f"[{math.degrees(lo):.0f}, {math.degrees(hi):.0f}] at t={data.time:.3f} s"
            )
        return True

    def _diverge(self, message: str) -> bool:
        self.diverged = True
        self.message = message
        return False

    # --- reading -------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def angle(self) -> float:
        return float(self.data.qpos[self.index.qpos])

    def moment_arms(self) -> tuple[float, float]:
        """−∂ℓ/∂q of each tendon at the current pose (m); positive flexes."""
        return moment_arms(self.data, self.index)

    def snapshot(self) -> Snapshot:
        """The arm now. Built after every 1 ms step (the controllers read it), hence positional
        fields and MjData read through the views held since ``__init__``."""
        mf, me = self.muscles
        ef, ee = self._eval_f, self._eval_e
        lm_f, lm_e = self.lm
        tl, (tf, te) = self._ten, self._tendon_ids
        return _new_snapshot(Snapshot, (
            self.data.time,
            self._qpos[self._q_id],
            self._qvel[self._dof_id],
            tuple(self.u),
            tuple(self.act),
            (lm_f, lm_e),
            (lm_f / mf.l0, lm_e / me.l0),
            (ef[1], ee[1]),
            (ef[1] / mf.vmax_ms, ee[1] / me.vmax_ms),
            (ef[2], ee[2]),
            (ef[3], ee[3]),
            (tl[tf], tl[te]),
            (ef[0], ee[0]),
            moment_arms_of(self._ten_j, self.index.ten_j_entries),
        ))
