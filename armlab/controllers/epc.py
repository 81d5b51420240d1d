"""EPC: equilibrium-point feedforward from a static model of the arm (DESIGN §3).

The predictor is the controller's *own* model of the plant — its own ``MjModel`` for geometry
and gravity, its own Thelen muscles for force — so it can be made wrong on purpose
(``model_error.*``) without touching the simulation. At the target q* with v = 0 it solves,
for the agonist activation a*, the torque balance

    r_f·F_f(a*, ℓ_f) + r_e·F_e(a_ant, ℓ_e) = τ_gravity(q*)

where F(a, ℓ) is the tendon force of a muscle at rest at musculotendon length ℓ
(``MuscleModel.static_tendon_force``) and r are signed moment arms (flexion positive).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
from scipy.optimize import brentq

from ..muscle import MIN_ACTIVATION, MuscleModel
from ..plant import apply_plant_params, load_model, moment_arms, muscle_models, plant_values  # noqa: F401 (re-export)
from .base import Controller

# Half-width of the finite difference for the joint stiffness (rad); small against the
# curvature of the force-length curves, large against brentq's tolerance.
STIFFNESS_STEP_RAD = 1e-4


@dataclass(frozen=True)
class Equilibrium:
    """The predictor's solution at one target. Pairs are (flexor, extensor)."""

    target_rad: float
    activation: tuple[float, float]  # (a*, a_ant)
    fiber_length_norm: tuple[float, float]  # l̃* = lM/L0 at rest at the target
    tendon_force: tuple[float, float]  # N
    moment_arm: tuple[float, float]  # m, signed (flexion positive)
    gravity_torque: float  # N·m the muscles must supply at q*
    residual: float  # N·m, muscle torque − gravity torque at the solution
    stiffness: float  # N·m/rad, −d(net torque)/dq at fixed activations; > 0 is stable
    reachable: bool  # False when a* hit [0.01, 1] without balancing


def predictor_values(values: dict[str, float]) -> dict[str, float]:
    """The parameters as the predictor believes them: F0 scaled by ``model_error.strength_pct``.

    The unknown payload needs no change here: the predictor reads ``payload_kg`` while the
    plant carries ``payload_kg + model_error.payload_kg`` (see :func:`plant_values`).
    """
    out = dict(values)
    scale = 1.0 + values.get("model_error.strength_pct", 0.0) / 100.0
    for m in ("flexor", "extensor"):
        out[f"{m}.max_isometric_force"] = values[f"{m}.max_isometric_force"] * scale
    return out


class EquilibriumPredictor:
    """Static model of the arm: musculotendon geometry and gravity from MuJoCo, forces from Thelen."""

    def __init__(self, values: dict[str, float], model_path: str | Path | None = None):
        self.model, self.index = load_model(model_path)
        apply_plant_params(self.model, self.index, values)
        self.data = mujoco.MjData(self.model)
        self.muscles: tuple[MuscleModel, MuscleModel] = muscle_models(values)

    def geometry(self, q: float) -> tuple[tuple[float, float], tuple[float, float], float]:
        """At joint angle q (rad), at rest: MTU lengths (m), signed moment arms (m), gravity torque (N·m)."""
        m, d, ix = self.model, self.data, self.index
        d.qpos[:] = 0.0
        d.qvel[:] = 0.0
        d.qpos[ix.qpos] = q
        mujoco.mj_forward(m, d)
        lengths = [float(d.ten_length[t]) for t in ix.tendons]
        arms = moment_arms(d, ix)
        # qfrc_bias at rest is the generalized gravity force the actuators must cancel
        return (lengths[0], lengths[1]), (arms[0], arms[1]), float(d.qfrc_bias[ix.dof])

    def net_torque(self, q: float, a: tuple[float, float]) -> float:
        """Muscle torque minus gravity torque at angle q with both muscles at rest (N·m)."""
        (lf, le), (rf, re), grav = self.geometry(q)
        mf, me = self.muscles
        return rf * mf.static_tendon_force(a[0], lf) + re * me.static_tendon_force(a[1], le) - grav

    def solve(self, target_rad: float, a_ant: float) -> Equilibrium:
        """a* balancing gravity at ``target_rad`` with the extensor held at ``a_ant``."""
        (lf, le), (rf, re), grav = self.geometry(target_rad)
        mf, me = self.muscles
        a_ant = min(1.0, max(MIN_ACTIVATION, a_ant))
        fe = me.static_tendon_force(a_ant, le)

        def residual(a: float) -> float:
            return rf * mf.static_tendon_force(a, lf) + re * fe - grav

        lo, hi = residual(MIN_ACTIVATION), residual(1.0)
        reachable = lo <= 0.0 <= hi
        if reachable:
            a_star = brentq(residual, MIN_ACTIVATION, 1.0, xtol=1e-14, rtol=1e-14)
        else:  # best effort: the bound nearer to balance
            a_star = MIN_ACTIVATION if abs(lo) < abs(hi) else 1.0
        a = (a_star, a_ant)
        h = STIFFNESS_STEP_RAD
        stiffness = -(self.net_torque(target_rad + h, a) - self.net_torque(target_rad - h, a)) / (2 * h)
        lm = (mf.static_fiber_length(a_star, lf), me.static_fiber_length(a_ant, le))
        return Equilibrium(
            target_rad=target_rad,
            activation=a,
            fiber_length_norm=(lm[0] / mf.l0, lm[1] / me.l0),
            tendon_force=(mf.static_tendon_force(a_star, lf), fe),
            moment_arm=(rf, re),
            gravity_torque=grav,
            residual=residual(a_star),
            stiffness=stiffness,
            reachable=reachable,
        )


def solve_equilibrium(values: dict[str, float], model_path: str | Path | None = None) -> Equilibrium:
    """EPC's solution for a trial's parameters, as the (possibly wrong) predictor sees them."""
    predictor = EquilibriumPredictor(predictor_values(values), model_path)
    return predictor.solve(math.radians(values["target_deg"]), values["antagonist_activation"])


class EpcController(Controller):
    """Open-loop step to the predicted equilibrium activations (a*, a_ant)."""

    name = "epc"
    groups = ("activation", "model_error")
    summary = "equilibrium-point feedforward: a step to the predicted (a*, a_ant)"

    def reset(self, values, model_path=None):
        self.a_ant = values["antagonist_activation"]
        self.predictor = EquilibriumPredictor(predictor_values(values), model_path)
        self._solve(values["target_deg"])

    def set_target(self, target_deg: float) -> None:
        """A new target mid-run: solve again with the same predictor (no model reload)."""
        self._solve(target_deg)

    def _solve(self, target_deg: float) -> None:
        self.eq = self.predictor.solve(math.radians(target_deg), self.a_ant)
        self.target = self.eq.target_rad
        self.feedforward = self.eq.activation
        self.u = self.feedforward

    def compute(self, snap):
        return self.u

    def signals(self):
        return {
            "feedforward.flexor": self.feedforward[0],
            "feedforward.extensor": self.feedforward[1],
            # 0 when no activation in [0.01, 1] balances the target (a* saturated)
            "reachable": float(self.eq.reachable),
        }
