"""The Thelen 2003 curves held to DESIGN.md §2's reference values, over ranges of inputs."""

import math

import numpy as np
import pytest

from armlab import muscle as M

STRAINS_AT_F0 = np.linspace(0.02, 0.12, 11)


def test_toe_constants_match_reference():
    assert M.tendon_toe_strain(0.04) == pytest.approx(0.024345, abs=5e-7)
    assert M.tendon_linear_stiffness(0.04) == pytest.approx(42.797, abs=5e-4)


@pytest.mark.parametrize("e0", STRAINS_AT_F0)
def test_tendon_force_is_one_at_strain_at_max_force(e0):
    assert M.tendon_force_length(e0, e0) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("e0", STRAINS_AT_F0)
def test_tendon_value_and_slope_continuous_at_toe(e0):
    toe = M.tendon_toe_strain(e0)
    h = toe * 1e-6
    below, at, above = (M.tendon_force_length(toe + d, e0) for d in (-h, 0.0, h))
    assert at == pytest.approx(M.TENDON_F_TOE, rel=1e-12)
    slope_left = (at - below) / h
    slope_right = (above - at) / h
    assert slope_left == pytest.approx(slope_right, rel=1e-4)
    assert slope_right == pytest.approx(M.tendon_linear_stiffness(e0), rel=1e-9)


def test_tendon_slack_and_monotonic():
    strains = np.linspace(-0.05, 0.1, 400)
    f = np.array([M.tendon_force_length(s, 0.04) for s in strains])
    assert np.all(f[strains <= 0] == 0.0)
    assert np.all(np.diff(f[strains > 0]) > 0)


def test_passive_force_length_reference_and_shape():
    assert M.passive_force_length(1.6) == pytest.approx(1.0, abs=1e-12)
    lengths = np.linspace(0.3, 2.0, 300)
    f = np.array([M.passive_force_length(x) for x in lengths])
    assert np.all(f[lengths <= 1.0] == 0.0)
    assert np.all(np.diff(f[lengths > 1.0]) > 0)


def test_active_force_length_peaks_at_optimal_length():
    assert M.active_force_length(1.0) == 1.0
    for d in np.linspace(0.01, 0.8, 30):
        assert M.active_force_length(1 + d) == pytest.approx(M.active_force_length(1 - d))
        assert M.active_force_length(1 + d) < 1.0
    assert M.active_force_length(1.0 + math.sqrt(M.FL_SHAPE_GAMMA)) == pytest.approx(math.exp(-1))


ACTIVATIONS = np.linspace(0.01, 1.0, 12)
FL_VALUES = np.linspace(0.2, 1.0, 5)


@pytest.mark.parametrize("a", ACTIVATIONS)
@pytest.mark.parametrize("fl", FL_VALUES)
def test_fiber_velocity_zero_when_force_equals_active_isometric(a, fl):
    assert M.fiber_velocity_norm(a, fl, a * fl) == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize("a", ACTIVATIONS)
def test_max_shortening_speed(a):
    assert M.fiber_velocity_norm(a, 1.0, 0.0) == pytest.approx(-(0.25 + 0.75 * a), rel=1e-12)
    m = M.MuscleModel(M.MuscleParams(900.0, 0.1, 0.05, 0.0, max_contraction_velocity=8.0))
    # A fiber whose tendon is slack produces no force: it shortens at the maximum speed.
    v = m.evaluate(a, 0.1, 0.1 + 0.04).fiber_velocity
    assert v == pytest.approx(-(0.25 + 0.75 * a) * 8.0 * 0.1, rel=1e-9)


@pytest.mark.parametrize("a", [0.05, 0.3, 1.0])
def test_force_velocity_monotonic_and_continuous_through_extrapolation(a):
    fl = 0.8
    forces = np.linspace(-0.2, 1.6 * a * fl, 2001)
    v = np.array([M.fiber_velocity_norm(a, fl, f) for f in forces])
    assert np.all(np.diff(v) > 0)  # more force demanded, faster lengthening
    jumps = np.abs(np.diff(v))
    assert jumps.max() < 20 * np.median(jumps)  # no step at 0 or at 0.95·Flen·a·fL


@pytest.mark.parametrize("a", [0.01, 0.2, 1.0])
@pytest.mark.parametrize("fl", [0.3, 1.0])
def test_force_velocity_extrapolation_is_tangent_at_both_ends(a, fl):
    """The linear pieces continue the curve's slope at F = 0 and at 0.95·Flen·a·fL."""
    for f0 in (0.0, M.FV_LINEAR_THRESHOLD * M.FV_FLEN * a * fl):
        h = 1e-7 * a * fl
        left = (M.fiber_velocity_norm(a, fl, f0) - M.fiber_velocity_norm(a, fl, f0 - h)) / h
        right = (M.fiber_velocity_norm(a, fl, f0 + h) - M.fiber_velocity_norm(a, fl, f0)) / h
        assert left == pytest.approx(right, rel=1e-4)
        v, dv_df, _ = M.fiber_velocity_slopes(a, fl, f0 + 2 * h)
        assert dv_df == pytest.approx(right, rel=1e-4)


def test_fiber_velocity_slopes_match_differences():
    rng = np.random.default_rng(5)
    for _ in range(500):
        a, fl = rng.uniform(0.01, 1), rng.uniform(0.1, 1)
        f = a * fl * rng.uniform(-0.5, 1.6)
        v, dv_df, dv_dafl = M.fiber_velocity_slopes(a, fl, f)
        h = 1e-7 * a * fl
        fd_f = (M.fiber_velocity_norm(a, fl, f + h) - M.fiber_velocity_norm(a, fl, f - h)) / (2 * h)
        hf = 1e-7 * fl  # vary a·fL through fL, activation (and so the 0.25 + 0.75a scale) fixed
        fd_afl = (M.fiber_velocity_norm(a, fl + hf, f) - M.fiber_velocity_norm(a, fl - hf, f)) / (2 * a * hf)
        kinks = (0.0, a * fl, M.FV_LINEAR_THRESHOLD * M.FV_FLEN * a * fl)
        if min(abs(f - k) for k in kinks) > 1e-4 * a * fl:
            assert dv_df == pytest.approx(fd_f, rel=1e-4)
            assert dv_dafl == pytest.approx(fd_afl, rel=1e-4, abs=1e-6)


def _integrate_activation(u, a0, tau_act, tau_deact, target_fraction, dt=1e-5):
    a, t = a0, 0.0
    goal = a0 + target_fraction * (u - a0)
    while (a < goal) if u > a0 else (a > goal):
        a += dt * M.activation_rate(u, a, tau_act, tau_deact)
        t += dt
    return t


@pytest.mark.parametrize("tau", [0.015, 0.05, 0.1])
def test_activation_rises_with_tau_act(tau):
    t = _integrate_activation(1.0, 0.01, tau, 0.1, 0.63)
    t2 = _integrate_activation(1.0, 0.01, 2 * tau, 0.1, 0.63)
    assert t2 == pytest.approx(2 * t, rel=1e-3)
    assert t == pytest.approx(_integrate_activation(1.0, 0.01, tau, 0.9, 0.63), rel=1e-9)
    # the effective time constant lies between τ_act·0.5 (a = 0) and τ_act·2 (a = 1)
    assert 0.5 * tau < t < 2.0 * tau


@pytest.mark.parametrize("tau", [0.05, 0.1, 0.3])
def test_activation_falls_with_tau_deact(tau):
    t = _integrate_activation(0.01, 1.0, 0.05, tau, 0.63)
    t2 = _integrate_activation(0.01, 1.0, 0.05, 2 * tau, 0.63)
    assert t2 == pytest.approx(2 * t, rel=1e-3)
    assert t == pytest.approx(_integrate_activation(0.01, 1.0, 0.5, tau, 0.63), rel=1e-9)


def test_activation_rate_formula():
    for a in ACTIVATIONS:
        assert M.activation_rate(1.0, a, 0.05, 0.1) == pytest.approx((1 - a) / (0.05 * (0.5 + 1.5 * a)))
        assert M.activation_rate(0.0, a, 0.05, 0.1) == pytest.approx(-a * (0.5 + 1.5 * a) / 0.1)


def _muscles():
    yield M.MuscleModel(M.MuscleParams(987.26, 0.0858, 0.0535, 0.0))
    yield M.MuscleModel(M.MuscleParams(798.52, 0.134, 0.143, math.degrees(0.2094)))


def _branch(m, a, x, lmt):
    """Which branches of the curves the state (a, lM = x, lMT) takes."""
    alpha = M.pennation_angle(x, m.thickness)
    strain = (lmt - x * math.cos(alpha)) / m.ls - 1.0
    f = M.tendon_force_length(strain, m.strain0) / math.cos(alpha) - M.passive_force_length(x / m.l0)
    afl = a * M.active_force_length(x / m.l0)
    return (strain <= 0, strain <= m.toe, x / m.l0 > 1, f <= 0, f <= afl,
            f < M.FV_LINEAR_THRESHOLD * M.FV_FLEN * afl, alpha >= M.MAX_PENNATION)


def _near_a_kink(m, a, lm, lmt, h, wrt="lm"):
    """True where a finite difference over ±h in ``wrt`` (lm, lmt or a) would straddle a branch."""
    lo, hi = ([a, lm, lmt] for _ in range(2))
    k = ("a", "lm", "lmt").index(wrt)
    lo[k] -= 2 * h
    hi[k] += 2 * h
    return _branch(m, *lo) != _branch(m, *hi)


@pytest.mark.parametrize("m", list(_muscles()), ids=["flexor", "extensor"])
def test_evaluate_agrees_with_the_named_curves(m):
    rng = np.random.default_rng(3)
    for _ in range(300):
        a = rng.uniform(0.01, 1.0)
        # from the shortest fiber allowed (pennation at its cap for the extensor) to 1.6 L0
        lm = m.l0 * rng.uniform(max(m.min_fiber_length / m.l0, 0.3), 1.6)
        lmt = lm + m.ls * rng.uniform(0.95, 1.06)
        ev = m.evaluate(a, lm, lmt)
        ft_n, v, alpha, lt = ev.tendon_force, ev.fiber_velocity, ev.pennation, ev.tendon_length
        alpha_ref = M.pennation_angle(lm, m.thickness)
        lt_ref = lmt - lm * math.cos(alpha_ref)
        ft_ref = M.tendon_force_length(lt_ref / m.ls - 1.0, m.strain0)
        ln = lm / m.l0
        f_act = ft_ref / math.cos(alpha_ref) - M.passive_force_length(ln)
        v_ref = M.fiber_velocity_norm(a, M.active_force_length(ln), f_act) * m.vmax_ms
        assert (alpha, lt) == pytest.approx((alpha_ref, lt_ref), rel=1e-12, abs=1e-15)
        assert ft_n == pytest.approx(ft_ref * m.f0, rel=1e-12, abs=1e-12)
        assert v == pytest.approx(v_ref, rel=1e-12, abs=1e-15)
        # the fiber-velocity slopes the stepping scheme uses, against central differences
        for wrt, slope, h, scale in (("lm", ev.dv_dlm, lm * 1e-7, m.vmax_ms / m.l0),
                                     ("lmt", ev.dv_dlmt, lmt * 1e-7, m.vmax_ms / m.l0),
                                     ("a", ev.dv_da, 1e-7, m.vmax_ms)):
            args = {"a": a, "lm": lm, "lmt": lmt}
            up, down = dict(args, **{wrt: args[wrt] + h}), dict(args, **{wrt: args[wrt] - h})
            fd = (m.evaluate(**up).fiber_velocity - m.evaluate(**down).fiber_velocity) / (2 * h)
            if not _near_a_kink(m, a, lm, lmt, h, wrt):
                assert slope == pytest.approx(fd, rel=1e-4, abs=1e-6 * scale), wrt


@pytest.mark.parametrize("m", list(_muscles()), ids=["flexor", "extensor"])
def test_static_fiber_length_is_at_rest(m):
    for a in np.linspace(0.01, 1.0, 9):
        for stretch in np.linspace(0.97, 1.3, 7):
            lmt = m.ls + stretch * m.l0
            lm = m.static_fiber_length(a, lmt)
            assert abs(m.evaluate(a, lm, lmt).fiber_velocity) < 1e-9 * m.vmax_ms
            assert m.static_residual(a, lm, lmt) == pytest.approx(0.0, abs=1e-9)


def test_pennation_constant_thickness_and_cap():
    h = 0.134 * math.sin(0.2094)
    assert M.pennation_angle(0.134, h) == pytest.approx(0.2094)
    assert M.pennation_angle(h * 1.0001, h) == pytest.approx(M.MAX_PENNATION)
    lengths = np.linspace(h * 1.2, 0.3, 50)
    angles = [M.pennation_angle(x, h) for x in lengths]
    assert np.all(np.diff(angles) < 0)
    assert all(x * math.sin(al) == pytest.approx(h) for x, al in zip(lengths, angles))


def test_invalid_muscle_parameters_are_refused():
    with pytest.raises(ValueError, match="positive"):
        M.MuscleModel(M.MuscleParams(900.0, 0.0, 0.05, 0.0))


def test_fiber_velocity_slope_with_pennation_at_its_cap():
    m = list(_muscles())[1]  # the pennated extensor
    for frac in (0.7, 0.9, 0.99):
        lm = frac * m.min_fiber_length  # below the cap's length α stays at acos(0.1)
        for stretch in (1.01, 1.02, 1.04):  # toe and linear tendon, away from slack
            lmt = lm * math.cos(M.MAX_PENNATION) + m.ls * stretch
            ev = m.evaluate(0.3, lm, lmt)
            assert ev.pennation == pytest.approx(M.MAX_PENNATION)
            for wrt, slope, x in (("lm", ev.dv_dlm, lm), ("lmt", ev.dv_dlmt, lmt)):
                h = x * 1e-7
                args = {"a": 0.3, "lm": lm, "lmt": lmt}
                up, down = dict(args, **{wrt: x + h}), dict(args, **{wrt: x - h})
                fd = (m.evaluate(**up).fiber_velocity - m.evaluate(**down).fiber_velocity) / (2 * h)
                assert slope == pytest.approx(fd, rel=1e-4), wrt
