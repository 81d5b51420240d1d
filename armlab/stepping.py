"""The muscles' stepping scheme, written once for one arm (floats) and a batch (arrays).

Each physics step of length dt advances the arm in this order (``ArmSim`` and ``BatchSim``):

1. the tendon forces of the current state drive MuJoCo's step (``mj_step2``); ``mj_step1``
   then brings the kinematics, hence each musculotendon length lMT, to the end of the step;
2. :func:`advance_activation`: the activation follows the step's constant excitation exactly,
   with its time constant frozen at the start of the step;
3. :func:`advance_fiber_length`: dlM/dt = vM(a, lM, lMT) linearised about the start of the
   step, with a and lMT ramping to their end-of-step values (both are known by then), and
   solved exactly over the step (exponential integrator);
4. the muscles are evaluated at the new state (``MuscleModel.evaluate``).

Why the inputs of the step: the fiber's time constant (fiber damping over tendon stiffness)
is about one 1 ms step. A fiber advanced with the lMT of the start of the step sees the step's
length change one step late: for that step it all goes into the tendon, whose force spikes by
its stiffness times the change — a damping of order stiffness × dt that exists only in the
numerics (it tripled the damping of the figure plants; issue 10). With λ = ∂vM/∂lM, z = λ·dt
and the step's input change c = ∂vM/∂lMT·ΔlMT + ∂vM/∂a·Δa, the linearised ODE
dlM/dt = vM + λ·(lM − lM0) + c·t/dt has the exact solution

    lM(dt) = lM0 + dt·(φ1(z)·vM + φ2(z)·c),   φ1 = (e^z − 1)/z,  φ2 = (e^z − 1 − z)/z²,

which tracks the quasi-static fiber where it is stiff (z ≪ −1: the tendon takes its share of
the length change, no more) and is second order where it is slow. Linearly implicit Euler with
end-of-step inputs, 1/(1 − z) for both weights, was tried too: it also removes the lag but
weighs a slow fiber's input change twice (φ2(0) = 1/2), 0.5° off the fine-step limit on the
less damped plants where this stays under 0.37° (closing note of issue 10). The activation
update is exact for a first-order lag, so it does not lead the excitation as explicit Euler
does (τ ≥ 25 ms there, so that is the smaller error).
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import numpy as np

from .muscle import MIN_ACTIVATION, MuscleEval


class Ops(NamedTuple):
    """The few non-arithmetic operations the scheme uses, for floats or for arrays."""

    exp: Callable[[Any], Any]
    absolute: Callable[[Any], Any]
    any: Callable[[Any], bool]
    minimum: Callable[[Any, Any], Any]
    maximum: Callable[[Any, Any], Any]
    where: Callable[[Any, Any, Any], Any]


SCALAR = Ops(math.exp, abs, bool, min, max, lambda cond, x, y: x if cond else y)
ARRAY = Ops(np.exp, np.abs, np.any, np.minimum, np.maximum, np.where)
SERIES_BELOW = 1e-3  # |z| under which φ1, φ2 come from their Taylor series (cancellation)


def advance_activation(u, a, tau_act, tau_deact, dt: float, ops: Ops = SCALAR):
    """Activation after dt at constant excitation u (Thelen's first-order lag, DESIGN §2).

    τ = τ_act(0.5 + 1.5a) rising, τ_deact/(0.5 + 1.5a) falling, held at the start value; the
    result is kept in [MIN_ACTIVATION, 1]. Floats, or arrays of one shape with ``ARRAY``.
    """
    k = 0.5 + 1.5 * a
    tau = ops.where(u > a, tau_act * k, tau_deact / k)
    a_next = u + (a - u) * ops.exp(-dt / tau)
    return ops.minimum(ops.maximum(a_next, MIN_ACTIVATION), 1.0)


def phi_weights(z, ops: Ops = SCALAR):
    """(φ1(z), φ2(z)) = ((e^z − 1)/z, (e^z − 1 − z)/z²); both → (1, 1/2) as z → 0."""
    small = ops.absolute(z) < SERIES_BELOW
    if not ops.any(small):  # the common case: every fiber stiff enough for the closed form
        ez = ops.exp(z)
        return (ez - 1.0) / z, (ez - 1.0 - z) / (z * z)
    zz = ops.where(small, -1.0, z)  # a harmless stand-in where the series is used
    ez = ops.exp(zz)
    phi1 = ops.where(small, 1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0)), (ez - 1.0) / zz)
    phi2 = ops.where(small, 0.5 + z * (1.0 / 6.0 + z * (1.0 / 24.0 + z / 120.0)), (ez - 1.0 - zz) / (zz * zz))
    return phi1, phi2


def advance_fiber_length(lm, ev: MuscleEval, d_lmt, d_a, min_fiber_length, dt: float, ops: Ops = SCALAR):
    """Fiber length (m) after dt: the linearised fiber ODE solved exactly over the step.

    ``ev`` is the muscle evaluated at the start of the step (a, lM, lMT); ``d_lmt`` (m) and
    ``d_a`` are the step's changes of lMT and activation, taken as ramps. Never below
    ``min_fiber_length``. Floats, or arrays of one shape with ``ARRAY``.
    """
    phi1, phi2 = phi_weights(ev.dv_dlm * dt, ops)
    change = ev.fiber_velocity * phi1 + (ev.dv_dlmt * d_lmt + ev.dv_da * d_a) * phi2
    return ops.maximum(lm + dt * change, min_fiber_length)
