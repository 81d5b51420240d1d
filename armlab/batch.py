"""Many arms stepped together: the Thelen math vectorised with numpy across the batch.

Each arm keeps its own ``MjData`` (and shares an ``MjModel`` with the arms of the same plant
setting); the muscles of all arms are one (N, 2) array per quantity. The muscles advance with
``ArmSim``'s scheme, the same functions of :mod:`armlab.stepping` on arrays, so a batched trial
and a single one agree to rounding. The per-arm Python work is
the two MuJoCo calls; everything else is a fixed number of numpy operations per step.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import mujoco
import numpy as np

from . import muscle as M
from .data_fields import DataFields
from .plant import apply_plant_params, load_physics_model, moment_arms, muscle_models
from .sim import CONTROL_PERIOD_S, RANGE_MARGIN_RAD, physics_substeps
from .stepping import ARRAY, advance_activation, advance_fiber_length

from .muscle import _E_KPE_M1, _FV_ECC, _FV_UPPER, _INV_AF  # the scalar model's folded constants

_SIN_MAX_PENNATION = math.sin(M.MAX_PENNATION)
_PE_RATE = M.PE_SHAPE_KPE / M.PE_STRAIN_AT_F0


class _Constants:
    """The model's scalar constants as arrays of one shape: numpy multiplies two arrays
    faster than an array by a Python float, and the muscle math is nothing but such calls."""

    def __init__(self, shape: tuple[int, ...]):
        values = {
            "zero": 0.0, "one": 1.0, "sin_max": _SIN_MAX_PENNATION,
            "fl_rate": -1.0 / M.FL_SHAPE_GAMMA, "fl_slope": -2.0 / M.FL_SHAPE_GAMMA,
            "pe_rate": _PE_RATE, "pe_scale": 1.0 / _E_KPE_M1, "pe_slope": _PE_RATE / _E_KPE_M1,
            "fv_a": 0.75, "fv_0": 0.25, "fv_upper": _FV_UPPER, "fv_flen": M.FV_FLEN,
            "fv_ecc": _FV_ECC, "neg_ecc": -_FV_ECC, "ecc_flen": _FV_ECC * M.FV_FLEN, "inv_af": _INV_AF,
        }
        for name, value in values.items():
            setattr(self, name, np.full(shape, value))


class BatchMuscles:
    """Constants of N×2 muscles as arrays; ``evaluate`` is ``MuscleModel.evaluate`` vectorised."""

    def __init__(self, models: list[tuple[M.MuscleModel, M.MuscleModel]]):
        def grid(attr: str) -> np.ndarray:
            return np.array([[getattr(m, attr) for m in pair] for pair in models], dtype=float)

        self.f0, self.l0, self.ls = grid("f0"), grid("l0"), grid("ls")
        self.vmax_ms, self.thickness = grid("vmax_ms"), grid("thickness")
        self.min_fiber_length, self.toe, self.klin = grid("min_fiber_length"), grid("toe"), grid("klin")
        self.tau_act, self.tau_deact = grid("tau_act"), grid("tau_deact")
        # the constants MuscleModel folds for its own hot path, so both evaluate the same numbers
        self.inv_ls, self.inv_l0, self.h2 = grid("_inv_ls"), grid("_inv_l0"), grid("_h2")
        self.toe_rate, self.toe_scale, self.klin_off = grid("_toe_rate"), grid("_toe_scale"), grid("_klin_off")
        self.toe_slope = self.toe_scale * self.toe_rate
        self.consts = _Constants(self.f0.shape)

    def evaluate(self, a: np.ndarray, lm: np.ndarray, lmt: np.ndarray) -> M.MuscleEval:
        """``MuscleModel.evaluate`` of every muscle; all arguments and fields (N, 2).

        Branches become masks; a branch's formula is only used where the scalar code would
        take it, so the two agree to rounding. Written for
        numpy's per-call cost, which dominates at these sizes: constants are (N, 2) arrays and
        temporaries are updated in place.
        """
        c = self.consts
        s = self.thickness / lm  # sin α; a thickness of 0 gives s = 0: never capped, α = 0
        capped = s >= c.sin_max
        np.minimum(s, c.sin_max, out=s)
        alpha = np.arcsin(s)
        cos_a = c.one - s * s
        np.sqrt(cos_a, out=cos_a)
        lt = lmt - lm * cos_a
        strain = lt * self.inv_ls
        strain -= c.one
        # tendon: slack ≤ 0 < toe ≤ ε_toe < linear
        linear = strain > self.toe
        e_toe = np.minimum(np.maximum(strain, c.zero), self.toe)
        e_toe *= self.toe_rate
        np.exp(e_toe, out=e_toe)
        ft_lin = self.klin * strain
        ft_lin += self.klin_off
        ft = e_toe - c.one
        ft *= self.toe_scale
        ft = np.where(linear, ft_lin, ft)
        dft = np.where(linear, self.klin, np.where(strain > c.zero, self.toe_slope * e_toe, c.zero))
        x = lm * self.inv_l0
        x -= c.one
        fl = x * x
        fl *= c.fl_rate
        np.exp(fl, out=fl)
        e_pe = np.maximum(x, c.zero)
        e_pe *= c.pe_rate
        np.exp(e_pe, out=e_pe)
        fpe = e_pe - c.one
        fpe *= c.pe_scale
        dfpe = np.where(x > c.zero, c.pe_slope * e_pe, c.zero)
        f = ft / cos_a
        f -= fpe
        # force-velocity: the hyperbola at fe = f clipped to [0, upper], extended linearly beyond
        afl = a * fl
        scale = c.fv_a * a
        scale += c.fv_0
        upper = c.fv_upper * afl
        fe = np.minimum(np.maximum(f, c.zero), upper)
        conc = fe <= afl
        b_ecc = afl * c.fv_flen
        b_ecc -= fe
        b_ecc *= c.fv_ecc
        b = fe * c.inv_af
        b += afl
        b = np.where(conc, b, b_ecc)
        v_e = fe - afl
        v_e *= scale
        v_e /= b
        dv_df = np.where(conc, c.inv_af, c.neg_ecc)
        dv_df *= v_e
        np.subtract(scale, dv_df, out=dv_df)
        dv_df /= b
        v = f - fe
        v *= dv_df
        v += v_e
        dv_dafl = np.where(conc, c.one, c.ecc_flen)
        dv_dafl *= v_e
        dv_dafl += scale
        dv_dafl /= b
        np.negative(dv_dafl, out=dv_dafl)
        outside = (f <= c.zero) | (f >= upper)  # rare: fiber at the ends of the curve
        if outside.any():
            dv_dafl = np.where(outside, -dv_df * f / afl, dv_dafl)
        # ∂F/∂lM through the tendon, the pennation and fPE; where α is capped it is fixed
        t_slope = dft * self.inv_ls
        p_slope = dfpe * self.inv_l0
        w = lm * cos_a
        w3 = w * w
        w3 *= w
        df = ft * self.h2
        df /= w3
        df += t_slope / (cos_a * cos_a)
        df += p_slope
        np.negative(df, out=df)
        if capped.any():
            df = np.where(capped, -t_slope - p_slope, df)
        dfl = c.fl_slope * x
        dfl *= fl
        dfl *= self.inv_l0
        dfl *= a
        dfl *= dv_dafl
        dv_dlm = dv_df * df
        dv_dlm += dfl
        dv_dlm *= self.vmax_ms
        dv_dlmt = dv_df * t_slope  # lMT moves only the tendon
        dv_dlmt /= cos_a
        dv_dlmt *= self.vmax_ms
        dv_da = c.fv_a * v  # a scales ṽ through (0.25 + 0.75a) and a·fL
        dv_da /= scale
        dv_da += dv_dafl * fl
        dv_da *= self.vmax_ms
        v *= self.vmax_ms
        return M.MuscleEval(ft * self.f0, v, alpha, lt, dv_dlm, dv_dlmt, dv_da)


class BatchSim:
    """N arms, each with its own parameter values. Arrays are (N,) per joint, (N, 2) per muscle."""

    def __init__(self, values: list[dict[str, float]], model_path: str | Path | None = None,
                 physics_dt: float | None = None):
        """``physics_dt`` (s) overrides the model's timestep, as in ``ArmSim``."""
        if not values:
            raise ValueError("a batch needs at least one arm")
        self.n = len(values)
        self.models, self.datas = [], []
        template, index = load_physics_model(model_path)  # compiled once: a sweep over payload
        # or friction has a setting per arm, and copying a compiled model is cheap
        # a diverged arm must keep its non-finite state for the vectorised check to see;
        # MuJoCo would otherwise reset it, which only a per-arm look at time reveals
        template.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
        self.substeps = physics_substeps(template, physics_dt, model_path or "models/elbow.xml")
        shared: dict[tuple[float, float], mujoco.MjModel] = {}  # one model per plant setting
        for v in values:
            key = (v["friction_loss"], v["payload_kg"])
            if key not in shared:
                model = copy.copy(template)  # MjModel's copy is a deep copy
                apply_plant_params(model, index, v)
                shared[key] = model
            self.models.append(shared[key])
            self.datas.append(mujoco.MjData(shared[key]))
        self.index = index
        self.physics_dt = float(template.opt.timestep)
        self.dt = CONTROL_PERIOD_S  # one step() call
        self._scalar_muscles = [muscle_models(v) for v in values]  # for reset's static solve
        self.muscles = BatchMuscles(self._scalar_muscles)
        kf, ke = index.ten_j_entries
        fields = {"qpos": (index.qpos,), "qvel": (index.dof,), "ctrl": index.actuators,
                  "ten_length": index.tendons}
        if kf >= 0 and ke >= 0:
            fields["ten_J"] = (kf, ke)
        self.fields = DataFields(self.datas, fields)
        self.values = values

    def reset(self, initial_deg: np.ndarray, activation: np.ndarray | None = None) -> None:
        initial_deg = np.broadcast_to(np.asarray(initial_deg, dtype=float), (self.n,))
        act = np.full((self.n, 2), M.MIN_ACTIVATION) if activation is None else np.array(activation, float)
        self.act = np.clip(act, M.MIN_ACTIVATION, 1.0)
        for m, d, q in zip(self.models, self.datas, initial_deg):
            mujoco.mj_resetData(m, d)
            d.qpos[self.index.qpos] = math.radians(q)
            mujoco.mj_forward(m, d)
        lmt = self.fields.get("ten_length")
        self.u = self.act.copy()
        self.time = 0.0
        self.diverged = np.zeros(self.n, dtype=bool)
        self.message = [""] * self.n
        self._arms = list(zip(self.models, self.datas))
        self.lm = np.empty((self.n, 2))
        no_rest = {}
        for i, (pair, ar, lr) in enumerate(zip(self._scalar_muscles, self.act, lmt)):
            try:
                self.lm[i] = [mm.static_fiber_length(a, l) for mm, a, l in zip(pair, ar, lr)]
            except (OverflowError, ValueError, ZeroDivisionError) as exc:
                # as ArmSim.reset: this arm's trial is over before it starts, the others run
                self.lm[i] = [mm.min_fiber_length for mm in pair]
                no_rest[i] = f"muscle model cannot start from rest here: {exc}"
        if no_rest:
            self._diverge(no_rest, 0.0)
        self._refresh(lmt)

    def step(self, u: np.ndarray) -> None:
        """Advance every live arm one control period with excitations ``u`` (N, 2), held."""
        c = self.muscles.consts
        if not np.isfinite(u).all():
            # as ArmSim.step: a divergence, not clipped to [0, 1]; the arm is not stepped with it
            bad = ~np.isfinite(u).all(axis=1) & ~self.diverged
            if bad.any():
                self._diverge({i: "a controller returned a non-finite excitation"
                               for i in np.flatnonzero(bad)}, self.time)
        u = np.minimum(np.maximum(u, c.zero), c.one)
        for _ in range(self.substeps):
            self._physics_step(u)

    def _physics_step(self, u: np.ndarray) -> None:
        """One physics step of every live arm, in the order of :mod:`armlab.stepping`."""
        self.fields.set("ctrl", self.eval.tendon_force)
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        for m, d in self._arms:
            step2(m, d)
            step1(m, d)
        # A batch's MjData outgrow the core's cache; stepping them in the opposite order next
        # time starts with the arms still cached (arms are independent: order is free)
        self._arms.reverse()
        dt, mus = self.physics_dt, self.muscles
        lmt = self.fields.get("ten_length")
        with np.errstate(all="ignore"):  # a blown-up arm's NaNs are caught in _refresh
            act = advance_activation(u, self.act, mus.tau_act, mus.tau_deact, dt, ARRAY)
            lm = advance_fiber_length(self.lm, self.eval, lmt - self.lmt, act - self.act,
                                      mus.min_fiber_length, dt, ARRAY)
        t_before = self.time
        if self.diverged.any():  # diverged arms keep their last state
            keep = self.diverged[:, None]
            act, lm, u = (np.where(keep, old, new) for old, new in ((self.act, act), (self.lm, lm), (self.u, u)))
        self.act, self.lm, self.u = act, lm, u
        self.time = t_before + dt
        self._refresh(lmt, t_before)

    def _refresh(self, lmt: np.ndarray, t_before: float = 0.0) -> None:
        """Muscles evaluated at the new state, the joints read, and the arms that failed in
        the step from ``t_before`` marked diverged."""
        with np.errstate(all="ignore"):
            self.eval = self.muscles.evaluate(self.act, self.lm, lmt)
        self.angle = self.fields.get("qpos")[:, 0]
        self.velocity = self.fields.get("qvel")[:, 0]
        self.lmt = lmt
        lo, hi = self.index.range_rad
        q, force, vel = self.angle, self.eval[0], self.eval[1]
        # whole-batch sums first: a finite sum and the extremes in range clear every arm at once
        total = float(q.sum() + force.sum() + vel.sum())
        if (math.isfinite(total) and q.min() >= lo - RANGE_MARGIN_RAD and q.max() <= hi + RANGE_MARGIN_RAD
                and not self.diverged.any()):
            return
        finite = np.isfinite(q + force[:, 0] + force[:, 1] + vel[:, 0] + vel[:, 1])
        bad = ~finite | (q < lo - RANGE_MARGIN_RAD) | (q > hi + RANGE_MARGIN_RAD)
        new = bad & ~self.diverged
        if new.any():
            self._diverge({i: "non-finite state" if not finite[i] else f"angle {math.degrees(q[i]):.1f} deg"
                           for i in np.flatnonzero(new)}, t_before)

    def _diverge(self, why: dict[int, str], t_before: float) -> None:
        """Mark arms diverged (``why``: arm → reason): from now on they are not stepped and
        keep the state they have."""
        for i, reason in why.items():
            self.diverged[i] = True
            self.message[i] = f"arm {i} diverged at t={t_before:.3f} s ({reason})"
        self._arms = [arm for arm, gone in zip(zip(self.models, self.datas), self.diverged) if not gone]

    def moment_arms(self) -> np.ndarray:
        """−∂ℓ/∂q of each arm's two tendons (N, 2), m; as ``ArmSim.moment_arms``."""
        if "ten_J" in self.fields:
            return -self.fields.get("ten_J")
        return np.array([moment_arms(d, self.index) for d in self.datas])
