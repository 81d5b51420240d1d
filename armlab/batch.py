"""Many arms stepped together: the Thelen math vectorised with numpy across the batch.

Each arm keeps its own ``MjModel`` (plant parameters may differ per arm) and ``MjData``; the
muscles of all arms are one (N, 2) array per quantity. The step order is exactly ``ArmSim``'s,
so a batched trial and a single one agree to rounding.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from . import muscle as M
from .plant import apply_plant_params, load_model, moment_arms, muscle_models
from .sim import RANGE_MARGIN_RAD

_SIN_MAX_PENNATION = math.sin(M.MAX_PENNATION)
_E_KTOE = math.exp(M.TENDON_K_TOE)
_E_KPE_M1 = math.exp(M.PE_SHAPE_KPE) - 1.0


class BatchMuscles:
    """Constants of N×2 muscles as arrays; ``evaluate`` is ``MuscleModel.evaluate`` vectorised."""

    def __init__(self, models: list[tuple[M.MuscleModel, M.MuscleModel]]):
        def grid(attr: str) -> np.ndarray:
            return np.array([[getattr(m, attr) for m in pair] for pair in models], dtype=float)

        self.f0, self.l0, self.ls = grid("f0"), grid("l0"), grid("ls")
        self.vmax_ms, self.thickness = grid("vmax_ms"), grid("thickness")
        self.min_fiber_length, self.toe, self.klin = grid("min_fiber_length"), grid("toe"), grid("klin")
        self.tau_act, self.tau_deact = grid("tau_act"), grid("tau_deact")

    def evaluate(self, a: np.ndarray, lm: np.ndarray, lmt: np.ndarray):
        """(tendon force N, fiber velocity m/s, pennation rad, tendon length m, ∂v/∂lM 1/s)."""
        h = self.thickness
        s = h / lm
        capped = (s >= _SIN_MAX_PENNATION) | (h <= 0.0)
        alpha = np.where(h <= 0.0, 0.0, np.where(s >= _SIN_MAX_PENNATION, M.MAX_PENNATION,
                                                  np.arcsin(np.minimum(s, 1.0))))
        cos_a = np.cos(alpha)
        lt = lmt - lm * cos_a
        strain = lt / self.ls - 1.0
        e_toe = np.exp(M.TENDON_K_TOE * np.minimum(strain, self.toe) / self.toe)
        slack, toe = strain <= 0.0, strain <= self.toe
        ft = np.where(slack, 0.0, np.where(toe, M.TENDON_F_TOE * (e_toe - 1.0) / (_E_KTOE - 1.0),
                                           self.klin * (strain - self.toe) + M.TENDON_F_TOE))
        dft = np.where(slack, 0.0, np.where(toe, M.TENDON_F_TOE * M.TENDON_K_TOE / self.toe * e_toe
                                            / (_E_KTOE - 1.0), self.klin))
        ln = lm / self.l0
        fl = np.exp(-((ln - 1.0) ** 2) / M.FL_SHAPE_GAMMA)
        stretched = ln > 1.0
        e_pe = np.exp(M.PE_SHAPE_KPE * (np.maximum(ln, 1.0) - 1.0) / M.PE_STRAIN_AT_F0)
        fpe = np.where(stretched, (e_pe - 1.0) / _E_KPE_M1, 0.0)
        dfpe = np.where(stretched, M.PE_SHAPE_KPE / M.PE_STRAIN_AT_F0 * e_pe / _E_KPE_M1, 0.0)
        v_norm, dv_df, dv_dafl = fiber_velocity_slopes(a, fl, ft / cos_a - fpe)
        w = lm * cos_a
        df = np.where(capped, -dft / self.ls,
                      -dft / (self.ls * cos_a * cos_a) - ft * h * h / np.where(capped, 1.0, w * w * w)) - dfpe / self.l0
        dfl = -2.0 * (ln - 1.0) / M.FL_SHAPE_GAMMA * fl / self.l0
        dv_dlm = (dv_df * df + dv_dafl * a * dfl) * self.vmax_ms
        return ft * self.f0, v_norm * self.vmax_ms, alpha, lt, dv_dlm

    def activation_rate(self, u: np.ndarray, a: np.ndarray) -> np.ndarray:
        k = 0.5 + 1.5 * a
        return np.where(u > a, (u - a) / (self.tau_act * k), (u - a) * k / self.tau_deact)


def fiber_velocity_slopes(a: np.ndarray, fl: np.ndarray, f: np.ndarray):
    """``muscle.fiber_velocity_slopes`` over arrays, branch for branch."""
    afl = a * fl
    scale = 0.25 + 0.75 * a
    upper = M.FV_LINEAR_THRESHOLD * M.FV_FLEN * afl
    k = (2.0 + 2.0 / M.FV_AF) / (M.FV_FLEN - 1.0)
    inside = (f > 0.0) & (f < upper)
    conc_in = f <= afl
    b_in = np.where(inside, np.where(conc_in, afl + f / M.FV_AF, k * (afl * M.FV_FLEN - f)), 1.0)
    v_in = scale * (f - afl) / b_in
    dv_df_in = scale / b_in - v_in / b_in * np.where(conc_in, 1.0 / M.FV_AF, -k)
    dv_dafl_in = -scale / b_in - v_in / b_in * np.where(conc_in, 1.0, k * M.FV_FLEN)
    concentric = f <= 0.0
    f0 = np.where(concentric, 0.0, upper)
    b0 = np.where(concentric, afl, k * (afl * M.FV_FLEN - upper))
    db = np.where(concentric, 1.0 / M.FV_AF, -k)
    v0 = scale * (f0 - afl) / b0
    slope = scale / b0 - scale * (f0 - afl) / (b0 * b0) * db
    return (np.where(inside, v_in, v0 + slope * (f - f0)), np.where(inside, dv_df_in, slope),
            np.where(inside, dv_dafl_in, -slope * f / afl))


class BatchSim:
    """N arms, each with its own parameter values. Arrays are (N,) per joint, (N, 2) per muscle."""

    def __init__(self, values: list[dict[str, float]], model_path: str | Path | None = None):
        if not values:
            raise ValueError("a batch needs at least one arm")
        self.n = len(values)
        self.models, self.datas = [], []
        shared: dict[tuple[float, float], mujoco.MjModel] = {}  # one model per plant setting
        for v in values:
            key = (v["friction_loss"], v["payload_kg"])
            if key not in shared:
                model, index = load_model(model_path)
                apply_plant_params(model, index, v)
                shared[key] = model
            self.models.append(shared[key])
            self.datas.append(mujoco.MjData(shared[key]))
        self.index = index
        self.dt = float(self.models[0].opt.timestep)
        self.muscles = BatchMuscles([muscle_models(v) for v in values])
        tf, te = index.tendons
        af, ae = index.actuators
        # views into each MjData stay valid for its lifetime: fetch them once
        self._ten = [d.ten_length for d in self.datas]
        self._ctrl = [d.ctrl for d in self.datas]
        self._qpos = [d.qpos for d in self.datas]
        self._qvel = [d.qvel for d in self.datas]
        self._tid, self._aid = [tf, te], (af, ae)
        self.values = values

    def reset(self, initial_deg: np.ndarray, activation: np.ndarray | None = None) -> None:
        initial_deg = np.broadcast_to(np.asarray(initial_deg, dtype=float), (self.n,))
        act = np.full((self.n, 2), M.MIN_ACTIVATION) if activation is None else np.array(activation, float)
        self.act = np.clip(act, M.MIN_ACTIVATION, 1.0)
        for m, d, q in zip(self.models, self.datas, initial_deg):
            mujoco.mj_resetData(m, d)
            d.qpos[self.index.qpos] = math.radians(q)
            mujoco.mj_forward(m, d)
        lmt = self._lmt()
        scalar = [muscle_models(v) for v in self.values]
        self.lm = np.array([[mm.static_fiber_length(a, l) for mm, a, l in zip(pair, ar, lr)]
                            for pair, ar, lr in zip(scalar, self.act, lmt)])
        self.u = self.act.copy()
        self.time = 0.0
        self.diverged = np.zeros(self.n, dtype=bool)
        self.message = [""] * self.n
        self.eval = self.muscles.evaluate(self.act, self.lm, lmt)

    def _lmt(self) -> np.ndarray:
        return np.array(self._ten)[:, self._tid]

    def step(self, u: np.ndarray) -> None:
        """Advance every live arm one timestep with excitations ``u`` (N, 2)."""
        u = np.clip(u, 0.0, 1.0)
        force, vel, jac = self.eval[0].tolist(), self.eval[1], self.eval[4]
        af, ae = self._aid
        live = ~self.diverged
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        t_before = self.time
        # mj_step1 needs only qpos/qvel, so the skeleton can finish its whole step before the
        # muscle states advance; the order of operations per arm is ArmSim's.
        arms = zip(self._ctrl, force, self.models, self.datas)
        if not live.all():
            arms = (arm for arm, ok in zip(arms, live.tolist()) if ok)
        for c, f, m, d in arms:
            c[af] = f[0]
            c[ae] = f[1]
            step2(m, d)
            step1(m, d)
        lmt = self._lmt()
        act = self.act + self.dt * self.muscles.activation_rate(u, self.act)
        # linearly implicit Euler on the fiber length, as ArmSim.step
        lm = self.lm + self.dt * vel / np.where(jac < 0.0, 1.0 - self.dt * jac, 1.0)
        lm = np.maximum(lm, self.muscles.min_fiber_length)
        self.act = np.where(live[:, None], np.clip(act, M.MIN_ACTIVATION, 1.0), self.act)
        self.lm = np.where(live[:, None], lm, self.lm)
        self.u = np.where(live[:, None], u, self.u)
        self.time = t_before + self.dt
        with np.errstate(all="ignore"):
            self.eval = self.muscles.evaluate(self.act, self.lm, lmt)
        self._check(live, t_before)

    def _check(self, live: np.ndarray, t_before: float) -> None:
        lo, hi = self.index.range_rad
        q = self.angle
        # MuJoCo resets an arm's data (time → 0) when its state turns non-finite or huge
        reset = np.array([d.time for d in self.datas]) <= t_before
        bad = live & (reset | ~np.isfinite(q) | (q < lo - RANGE_MARGIN_RAD) | (q > hi + RANGE_MARGIN_RAD)
                      | ~np.isfinite(self.eval[0]).all(axis=1) | ~np.isfinite(self.act).all(axis=1))
        if bad.any():
            for i in np.flatnonzero(bad):
                self.diverged[i] = True
                why = "non-finite state" if reset[i] or not np.isfinite(q[i]) else f"angle {math.degrees(q[i]):.1f} deg"
                self.message[i] = f"arm {i} diverged at t={t_before:.3f} s ({why})"

    def moment_arms(self) -> np.ndarray:
        """−∂ℓ/∂q of each arm's two tendons (N, 2), m; as ``ArmSim.moment_arms``."""
        return np.array([moment_arms(d, self.index) for d in self.datas])

    @property
    def angle(self) -> np.ndarray:
        return np.array(self._qpos)[:, self.index.qpos]

    @property
    def velocity(self) -> np.ndarray:
        return np.array(self._qvel)[:, self.index.dof]
