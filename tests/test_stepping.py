"""The stepping scheme's pieces, on floats and on arrays alike."""

import math

import numpy as np
import pytest

from armlab.muscle import MIN_ACTIVATION, MuscleEval
from armlab.stepping import ARRAY, SCALAR, advance_activation, advance_fiber_length, phi_weights


def _phi_exact(z):
    # reference: φ1, φ2 from their power series summed far past convergence
    p1 = p2 = 0.0
    term = 1.0
    for k in range(60):
        p1 += term / math.factorial(k + 1)
        p2 += term / math.factorial(k + 2)
        term *= z
    return p1, p2


@pytest.mark.parametrize("z", [-30.0, -2.0, -0.5, -1e-2, -1e-3, -3e-4, 0.0, 2e-4, 5e-3, 0.3])
def test_phi_weights_on_both_sides_of_the_series_switch(z):
    want = _phi_exact(z) if abs(z) < 5 else ((math.exp(z) - 1) / z, (math.exp(z) - 1 - z) / z**2)
    assert phi_weights(z) == pytest.approx(want, rel=1e-9)


def test_phi_weights_on_arrays_match_floats_including_a_mixed_batch():
    z = np.array([[-2.0, 0.0], [-1e-4, -0.7]])  # one entry needs the series, the others do not
    p1, p2 = phi_weights(z, ARRAY)
    for (i, j), x in np.ndenumerate(z):
        assert (p1[i, j], p2[i, j]) == pytest.approx(phi_weights(float(x)), rel=1e-12)
    q1, q2 = phi_weights(np.array([-2.0, -0.7]), ARRAY)  # no series at all: the closed form
    assert q1 == pytest.approx([phi_weights(-2.0)[0], phi_weights(-0.7)[0]], rel=1e-12)


def test_fiber_step_is_exact_for_a_linear_fiber_with_ramping_inputs():
    """dlM/dt = λ(lM − l*) + c·t/dt over one step: the scheme's closed form is its exact solution."""
    lam, l_star, lm0, dt, c = -800.0, 0.09, 0.1, 1e-3, 0.05
    ev = MuscleEval(0.0, lam * (lm0 - l_star), 0.0, 0.0, lam, 1.0, 0.0)  # ∂v/∂lMT = 1: c comes in as ΔlMT·1
    got = advance_fiber_length(lm0, ev, c, 0.0, 0.0, dt)  # ∂v/∂lMT·ΔlMT = c: v grows by c over the step
    # exact: x(t) = lM − l*, x' = λx + c·t/dt
    x0 = lm0 - l_star
    exact = x0 * math.exp(lam * dt) + c / dt * (math.exp(lam * dt) - 1 - lam * dt) / lam**2
    assert got - l_star == pytest.approx(exact, rel=1e-12)


def test_activation_step_is_the_exact_lag_and_stays_in_bounds():
    a, u, dt, tau_act, tau_deact = 0.2, 0.9, 1e-3, 0.05, 0.1
    tau = tau_act * (0.5 + 1.5 * a)
    assert advance_activation(u, a, tau_act, tau_deact, dt) == pytest.approx(u + (a - u) * math.exp(-dt / tau))
    assert advance_activation(0.0, 0.011, tau_act, tau_deact, 10.0) == MIN_ACTIVATION
    arr = advance_activation(np.array([0.9, 0.0]), np.array([0.2, 0.5]), tau_act, tau_deact, dt, ARRAY)
    assert arr.tolist() == pytest.approx([advance_activation(0.9, 0.2, tau_act, tau_deact, dt, SCALAR),
                                          advance_activation(0.0, 0.5, tau_act, tau_deact, dt, SCALAR)])
