"""Thelen 2003 musculotendon model, as OpenSim's ``Thelen2003Muscle`` implements it.

The fiber-length ODE is stiff (its time constant is about one 1 ms step, far less at low
activation), so ``evaluate`` also returns the slopes of the fiber velocity that the stepping
scheme (:mod:`armlab.stepping`) needs for a linearly implicit step.

Every curve is a pure function of normalized quantities (lengths in optimal fiber lengths L0,
strains dimensionless, forces in max isometric force F0, velocities in Vmax·L0). Scalar math
with :mod:`math` on purpose: two muscles per step, where numpy's per-call overhead would
dominate. ``MuscleModel.evaluate`` is the one hot-path function; it calls nothing but ``math``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from scipy.optimize import brentq

# --- Constants of the model (Thelen 2003; OpenSim Thelen2003Muscle defaults) -----------------
FL_SHAPE_GAMMA = 0.45  # active force-length Gaussian width (Thelen eq. 3, OpenSim FlShape)
PE_SHAPE_KPE = 5.0  # passive force-length exponential shape (OpenSim KshapePassive)
PE_STRAIN_AT_F0 = 0.6  # fiber strain at which passive force equals F0 (OpenSim FmaxMuscleStrain)
TENDON_K_TOE = 3.0  # tendon toe-region exponential shape (Thelen eq. 1, OpenSim)
TENDON_F_TOE = 0.33  # normalized tendon force at the end of the toe region (OpenSim)
FV_AF = 0.25  # force-velocity shape factor Af (OpenSim Af)
FV_FLEN = 1.4  # max normalized eccentric force Flen (OpenSim Flen)
FV_LINEAR_THRESHOLD = 0.95  # fraction of the eccentric asymptote where extrapolation starts
MIN_ACTIVATION = 0.01  # OpenSim minimum_activation
MAX_PENNATION = math.acos(0.1)  # OpenSim maximum_pennation_angle (rad)
MIN_FIBER_FRACTION_UNPENNATED = 0.01  # minimum fiber length / L0 when alpha0 = 0

_E_KTOE = math.exp(TENDON_K_TOE)
_E_KPE_M1 = math.exp(PE_SHAPE_KPE) - 1.0
_INV_AF = 1.0 / FV_AF
_FV_ECC = (2.0 + 2.0 / FV_AF) / (FV_FLEN - 1.0)  # slope factor of b on the eccentric side
_FV_UPPER = FV_LINEAR_THRESHOLD * FV_FLEN  # × a·fL: where the eccentric extrapolation starts


# --- Curves -------------------------------------------------------------------------------------
def active_force_length(l_norm: float) -> float:
    """fL(l̃) = exp(−(l̃ − 1)²/γ); l̃ = lM/L0."""
    return math.exp(-((l_norm - 1.0) ** 2) / FL_SHAPE_GAMMA)


def passive_force_length(l_norm: float) -> float:
    """fPE(l̃): zero below optimal length, exponential above; fPE(1 + ε0M) = 1."""
    if l_norm <= 1.0:
        return 0.0
    return (math.exp(PE_SHAPE_KPE * (l_norm - 1.0) / PE_STRAIN_AT_F0) - 1.0) / _E_KPE_M1


def tendon_toe_strain(strain_at_f0: float) -> float:
    """ε_toe = 99·ε0T·e³/(166e³ − 67): strain where the toe region ends (Thelen eq. 1)."""
    return 99.0 * strain_at_f0 * _E_KTOE / (166.0 * _E_KTOE - 67.0)


def tendon_linear_stiffness(strain_at_f0: float) -> float:
    """k_lin = 0.67/(ε0T − ε_toe): slope of the linear region, in F0 per unit strain."""
    return (1.0 - TENDON_F_TOE) / (strain_at_f0 - tendon_toe_strain(strain_at_f0))


def tendon_force_length(strain: float, strain_at_f0: float) -> float:
    """fT(ε): 0 when slack, exponential toe up to ε_toe, linear above; fT(ε0T) = 1."""
    if strain <= 0.0:
        return 0.0
    toe = tendon_toe_strain(strain_at_f0)
    if strain <= toe:
        return TENDON_F_TOE * (math.exp(TENDON_K_TOE * strain / toe) - 1.0) / (_E_KTOE - 1.0)
    return tendon_linear_stiffness(strain_at_f0) * (strain - toe) + TENDON_F_TOE


def pennation_angle(fiber_length: float, thickness: float) -> float:
    """α = asin(h/lM) for a constant-thickness parallelogram, capped at acos(0.1). rad."""
    if thickness <= 0.0:
        return 0.0
    s = thickness / fiber_length
    return MAX_PENNATION if s >= math.sin(MAX_PENNATION) else math.asin(s)


def fiber_velocity_norm(activation: float, f_l: float, f_active: float) -> float:
    """Normalized fiber velocity ṽ (units of Vmax·L0) from Thelen eqs. 6-7 (OpenSim calcdlceN).

    ``f_active`` = a·fL·fV is the normalized active fiber force the tendon demands. Outside
    0 < F < 0.95·a·fL·Flen the curve is extended linearly from its last valid point.
    """
    return fiber_velocity_slopes(activation, f_l, f_active)[0]


def fiber_velocity_slopes(activation: float, f_l: float, f_active: float) -> tuple[float, float, float]:
    """(ṽ, ∂ṽ/∂F, ∂ṽ/∂(a·fL)) of :func:`fiber_velocity_norm`."""
    afl = activation * f_l
    scale = 0.25 + 0.75 * activation
    upper = FV_LINEAR_THRESHOLD * FV_FLEN * afl
    if 0.0 < f_active < upper:
        d = f_active - afl
        if f_active <= afl:
            b = afl + f_active / FV_AF
            db_df, db_dafl = 1.0 / FV_AF, 1.0
        else:
            b = _FV_ECC * (afl * FV_FLEN - f_active)
            db_df, db_dafl = -_FV_ECC, _FV_ECC * FV_FLEN
        v = scale * d / b
        return v, scale / b - v / b * db_df, -scale / b - v / b * db_dafl
    if f_active <= 0.0:
        f0, b, db = 0.0, afl, 1.0 / FV_AF
    else:
        f0, b, db = upper, _FV_ECC * (afl * FV_FLEN - upper), -_FV_ECC
    v0 = scale * (f0 - afl) / b
    slope = scale / b - scale * (f0 - afl) / (b * b) * db
    # on both extrapolated lines v0 and slope·f0 do not depend on a·fL, and slope ∝ 1/(a·fL)
    return v0 + slope * (f_active - f0), slope, -slope * f_active / afl


def activation_rate(excitation: float, activation: float, tau_act: float, tau_deact: float) -> float:
    """da/dt (1/s): τ = τ_act(0.5 + 1.5a) rising, τ_deact/(0.5 + 1.5a) falling (Thelen eq. 1)."""
    if excitation > activation:
        return (excitation - activation) / (tau_act * (0.5 + 1.5 * activation))
    return (excitation - activation) * (0.5 + 1.5 * activation) / tau_deact


class MuscleEval(NamedTuple):
    """One muscle's equilibrium-tendon state at (a, lM, lMT), with the slopes of its fiber
    velocity vM that the stepping scheme needs. Floats for one muscle, arrays for a batch."""

    tendon_force: float  # N
    fiber_velocity: float  # m/s
    pennation: float  # rad
    tendon_length: float  # m
    dv_dlm: float  # ∂vM/∂lM at fixed a and lMT, 1/s
    dv_dlmt: float  # ∂vM/∂lMT at fixed a and lM, 1/s
    dv_da: float  # ∂vM/∂a at fixed lM and lMT, m/s


_new_eval = tuple.__new__


# --- One muscle ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class MuscleParams:
    """Parameters of one musculotendon unit; names follow OpenSim."""

    max_isometric_force: float  # F0, N
    optimal_fiber_length: float  # L0, m
    tendon_slack_length: float  # Ls, m
    pennation_angle_deg: float  # α0 at optimal fiber length, deg
    max_contraction_velocity: float = 10.0  # Vmax, L0/s
    tendon_strain_at_max_force: float = 0.04  # ε0T
    tau_act_s: float = 0.05
    tau_deact_s: float = 0.10


class MuscleModel:
    """Derived constants of one muscle and its state derivatives."""

    def __init__(self, p: MuscleParams):
        if p.max_isometric_force < 0 or p.optimal_fiber_length <= 0 or p.tendon_slack_length <= 0:
            raise ValueError(f"muscle parameters must be positive: {p}")
        self.params = p
        self.f0 = p.max_isometric_force
        self.l0 = p.optimal_fiber_length
        self.ls = p.tendon_slack_length
        self.vmax_ms = p.max_contraction_velocity * p.optimal_fiber_length
        self.thickness = p.optimal_fiber_length * math.sin(math.radians(p.pennation_angle_deg))
        self.min_fiber_length = (
            self.thickness / math.sin(MAX_PENNATION)
            if self.thickness > 0
            else MIN_FIBER_FRACTION_UNPENNATED * p.optimal_fiber_length
        )
        self.strain0 = p.tendon_strain_at_max_force
        self.toe = tendon_toe_strain(self.strain0)
        self.klin = tendon_linear_stiffness(self.strain0)
        self.tau_act = p.tau_act_s
        self.tau_deact = p.tau_deact_s
        # constants of the hot path, folded once
        self._inv_ls, self._inv_l0 = 1.0 / self.ls, 1.0 / self.l0
        self._toe_rate = TENDON_K_TOE / self.toe
        self._toe_scale = TENDON_F_TOE / (_E_KTOE - 1.0)
        self._klin_off = TENDON_F_TOE - self.klin * self.toe
        self._h2 = self.thickness * self.thickness

    def evaluate(self, a: float, lm: float, lmt: float) -> MuscleEval:
        """Equilibrium-tendon state at (activation, fiber length m, MTU length m).

        Inlined copies of the curves above, because this runs twice per 1 ms step; tests hold
        it to them and its slopes to finite differences.
        """
        h = self.thickness
        if h > 0.0:
            s = h / lm
            capped = s >= 0.99498743710662  # sin(MAX_PENNATION)
            alpha = MAX_PENNATION if capped else math.asin(s)
            cos_a = math.cos(alpha)
        else:
            alpha, cos_a, capped = 0.0, 1.0, True
        lt = lmt - lm * cos_a
        strain = lt * self._inv_ls - 1.0
        if strain <= 0.0:
            ft = dft = 0.0
        elif strain <= self.toe:
            e = math.exp(self._toe_rate * strain)
            ft = self._toe_scale * (e - 1.0)
            dft = self._toe_scale * self._toe_rate * e
        else:
            ft = self.klin * strain + self._klin_off
            dft = self.klin
        inv_l0 = self._inv_l0
        ln = lm * inv_l0
        x = ln - 1.0
        fl = math.exp(-x * x / FL_SHAPE_GAMMA)
        if x > 0.0:
            e = math.exp(PE_SHAPE_KPE / PE_STRAIN_AT_F0 * x)
            fpe, dfpe = (e - 1.0) / _E_KPE_M1, PE_SHAPE_KPE / PE_STRAIN_AT_F0 / _E_KPE_M1 * e
        else:
            fpe = dfpe = 0.0
        f = ft / cos_a - fpe
        # force-velocity: fiber_velocity_slopes, inlined
        afl = a * fl
        scale = 0.25 + 0.75 * a
        upper = _FV_UPPER * afl
        if 0.0 < f < upper:
            if f <= afl:
                b = afl + f * _INV_AF
                db_df, db_dafl = _INV_AF, 1.0
            else:
                b = _FV_ECC * (afl * FV_FLEN - f)
                db_df, db_dafl = -_FV_ECC, _FV_ECC * FV_FLEN
            v = scale * (f - afl) / b
            dv_df = (scale - v * db_df) / b
            dv_dafl = (-scale - v * db_dafl) / b
        else:
            if f <= 0.0:
                f0, b, db = 0.0, afl, _INV_AF
            else:
                f0, b, db = upper, _FV_ECC * (afl * FV_FLEN - upper), -_FV_ECC
            dv_df = scale / b - scale * (f0 - afl) / (b * b) * db
            v = scale * (f0 - afl) / b + dv_df * (f - f0)
            dv_dafl = -dv_df * f / afl
        # ∂F/∂lM of the demanded active force, through the tendon, the pennation and fPE
        if capped:  # α fixed: lT moves by cos α per unit lM and fT/cos α by fT'/Ls
            df = -dft * self._inv_ls - dfpe * inv_l0
        else:
            w = lm * cos_a  # = sqrt(lM² − h²); d(lM cos α)/dlM = 1/cos α, d(1/cos α)/dlM = −h²/w³
            df = -dft * self._inv_ls / (cos_a * cos_a) - ft * self._h2 / (w * w * w) - dfpe * inv_l0
        dfl = -2.0 / FL_SHAPE_GAMMA * x * fl * inv_l0
        vmax = self.vmax_ms
        # lMT moves only the tendon: ∂F/∂lMT = fT'/(Ls cos α); a scales ṽ through (0.25 + 0.75a)
        # and a·fL
        return _new_eval(MuscleEval, (  # tuple.__new__: half the cost of MuscleEval(...) per step
            ft * self.f0, v * vmax, alpha, lt, (dv_df * df + dv_dafl * a * dfl) * vmax,
            dv_df * dft * self._inv_ls / cos_a * vmax, (0.75 * v / scale + dv_dafl * fl) * vmax,
        ))

    def static_residual(self, a: float, lm: float, lmt: float) -> float:
        """fT(lT) − (a·fL + fPE)·cos α: zero where the fiber at rest balances the tendon."""
        alpha = pennation_angle(lm, self.thickness)
        cos_a = math.cos(alpha)
        ft = tendon_force_length((lmt - lm * cos_a) / self.ls - 1.0, self.strain0)
        ln = lm / self.l0
        return ft - (a * active_force_length(ln) + passive_force_length(ln)) * cos_a

    def static_fiber_length(self, a: float, lmt: float) -> float:
        """Fiber length (m) at which the muscle is in static equilibrium (ṽ = 0) at MTU length lmt."""
        lo = self.min_fiber_length
        width = lmt - self.ls  # fiber's projection along the tendon when the tendon is just slack
        if width <= 0.0:
            return max(lo, self.thickness)
        hi = math.hypot(width, self.thickness)
        if hi <= lo:
            return lo
        f_lo = self.static_residual(a, lo, lmt)
        if f_lo <= 0.0:
            return lo
        return brentq(lambda lm: self.static_residual(a, lm, lmt), lo, hi, xtol=1e-12, rtol=1e-12)

    def static_tendon_force(self, a: float, lmt: float) -> float:
        """Tendon force (N) of the muscle at rest at MTU length lmt and activation a."""
        lm = self.static_fiber_length(a, lmt)
        alpha = pennation_angle(lm, self.thickness)
        return self.f0 * tendon_force_length((lmt - lm * math.cos(alpha)) / self.ls - 1.0, self.strain0)
