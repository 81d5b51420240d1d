"""The EPC family against DESIGN §3: reference solutions, closed-loop outcomes, switching."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from armlab import params as P
from armlab.controllers import CONTROLLERS, make_controller
from armlab.controllers.epc import EquilibriumPredictor, plant_values, solve_equilibrium
from armlab.sim import ArmSim, Snapshot
from armlab.trial import run_trial

EVERY = 10  # record every 10 ms: enough for end states and switch times
SETTLE, ERROR_ONLY, UNGATED = (float(P.GATE_MODES.index(m)) for m in ("settle", "error", "ungated"))


def values(**kw):
    return P.resolve({k.replace("__", "."): v for k, v in kw.items()})


def run(controller, duration, **kw):
    return run_trial(values(**kw), controller, duration, record_every=EVERY)


def test_every_paper_controller_is_registered():
    expected = {"constant", "epc", "epc-gsc", "fepc", "fepc-gsc", "fepc-freeze-gsc", "fepc-then-gsc"}
    assert expected <= set(CONTROLLERS)
    declared = {p.group for p in P.PARAMS}
    for name, cls in CONTROLLERS.items():
        assert set(cls.groups) <= declared, f"{name} reads an undeclared group"


# --- EPC predictor -----------------------------------------------------------------------------
@pytest.mark.parametrize("a_ant, a_star", [(0.05, 0.2091), (0.10, 0.2457), (0.20, 0.3201)])
def test_epc_matches_reference_activation(a_ant, a_star):
    eq = solve_equilibrium(values(antagonist_activation=a_ant))
    assert eq.reachable
    assert eq.activation == (pytest.approx(a_star, abs=1e-3), a_ant)
    assert abs(eq.residual) < 1e-6  # N·m


def test_epc_torque_balance_checked_independently():
    """Recompute the static torque from the predictor's forces and MuJoCo's gravity."""
    v = values(antagonist_activation=0.1)
    eq = solve_equilibrium(v)
    torque = sum(r * f for r, f in zip(eq.moment_arm, eq.tendon_force))
    assert abs(torque - eq.gravity_torque) < 1e-6
    assert eq.gravity_torque == pytest.approx(2.636, abs=2e-3)  # DESIGN §1
    assert eq.stiffness == pytest.approx(2.04, abs=0.02)  # DESIGN §3, N·m/rad


def test_fepc_at_rest_on_target_outputs_the_epc_step():
    v = values()
    ctrl = make_controller("fepc")
    ctrl.reset(v)
    eq = ctrl.eq
    l0 = (v["flexor.optimal_fiber_length"], v["extensor.optimal_fiber_length"])
    lm = tuple(n * l for n, l in zip(eq.fiber_length_norm, l0))
    z = (0.0, 0.0)
    snap = Snapshot(0.0, eq.target_rad, 0.0, z, eq.activation, lm, eq.fiber_length_norm, z, z, z, z, z, z, z)
    assert ctrl.compute(snap) == pytest.approx(eq.activation, abs=1e-12)
    stretched = Snapshot(0.0, eq.target_rad, 0.0, z, eq.activation, lm,
                         (eq.fiber_length_norm[0] + 0.01, eq.fiber_length_norm[1]), z, (0.02, 0.0), z, z, z, z, z)
    u = ctrl.compute(stretched)
    assert u[0] == pytest.approx(eq.activation[0] + v["fepc.k_l"] * 0.01 + v["fepc.k_v"] * 0.02, abs=1e-12)


# --- closed loop ------------------------------------------------------------------------------
def test_epc_gsc_reaches_target_with_defaults():
    # The small band's Ki (0.2 × 0.12/rad) is slow: within 0.1° only after ~19 s with the defaults.
    trial = run("epc-gsc", 30.0)
    assert not trial.diverged
    assert abs(trial.final_angle_deg - 75.0) < 0.1


def true_rest_angle(v):
    """Where the *plant* (with its real payload and strength) rests under EPC's activations,
    without friction: the root of its net static torque near the target."""
    eq = solve_equilibrium(v)
    plant = EquilibriumPredictor(plant_values(v))
    return math.degrees(brentq(lambda q: plant.net_torque(q, eq.activation), math.radians(20), math.radians(125)))


@pytest.mark.parametrize(
    "error, sign",
    [({"model_error.payload_kg": 0.2}, +1), ({"model_error.strength_pct": 10.0}, +1),
     ({"model_error.strength_pct": -10.0}, -1)],
)
def test_epc_model_error_leaves_predicted_steady_error(error, sign):
    """Without friction, EPC's only error is its model's: sign and size as the plant's statics say.
    An unknown payload or an overestimated strength leaves the arm short (e > 0)."""
    v = P.resolve({"friction_loss": 0.0, **error})
    trial = run_trial(v, "epc", 15.0, record_every=EVERY)
    e = 75.0 - trial.final_angle_deg
    assert np.sign(e) == sign and abs(e) > 1.0
    assert trial.final_angle_deg == pytest.approx(true_rest_angle(v), abs=0.2)


def test_epc_without_model_error_or_friction_hits_target():
    trial = run("epc", 15.0, friction_loss=0.0)
    assert abs(trial.final_angle_deg - 75.0) < 0.05


@pytest.mark.parametrize("error", [{"model_error__payload_kg": 0.2}, {"model_error__strength_pct": 10.0}])
def test_epc_model_error_adds_to_the_friction_shortfall(error):
    base = run("epc", 10.0).final_angle_deg  # friction alone leaves the arm short of 75°
    assert base < 75.0
    assert run("epc", 10.0, **error).final_angle_deg < base - 1.0


@pytest.fixture(scope="module")
def scheme_runs():
    return {
        (c, a): run(c, 10.0, antagonist_activation=a)
        for c in ("fepc-freeze-gsc", "fepc-then-gsc")
        for a in (0.05, 0.1, 0.2)
    }


@pytest.mark.parametrize("controller", ["fepc-freeze-gsc", "fepc-then-gsc"])
@pytest.mark.parametrize("a_ant", [0.05, 0.1, 0.2])
def test_segmented_schemes_reach_target(scheme_runs, controller, a_ant):
    trial = scheme_runs[(controller, a_ant)]
    assert not trial.diverged
    assert abs(trial.final_angle_deg - 75.0) < 0.1


def test_scheme1_switches_when_error_falls_below_e_fix(scheme_runs):
    trial = scheme_runs[("fepc-freeze-gsc", 0.1)]
    seg, err = trial.column("ctrl.segment"), np.abs(75.0 - trial.angle_deg)
    k = int(np.argmax(seg > 0.5))
    assert seg[0] == 0 and seg[-1] == 1 and np.all(seg[k:] == 1)
    e_fix = P.BY_NAME["scheme.e_fix_deg"].default
    assert np.all(err[:k] >= e_fix - 0.5)  # recorded every 10 ms: allow the last 10 ms of motion
    assert err[k] < e_fix
    # frozen: no more length feedback, the flexor gets a* plus the PID only
    ff, p, i, d = (trial.column(f"ctrl.{s}")[k + 1:] for s in ("feedforward.flexor", "p", "i", "d"))
    assert np.all(trial.column("ctrl.reflex.flexor")[k + 1:] == 0.0)
    u = trial.column("excitation.flexor")[k + 1:]  # a row holds the step's u and the signals behind it
    assert u == pytest.approx(np.clip(ff + p + i + d, 0.01, 1), abs=1e-12)


def test_scheme1_threshold_moves_the_switch():
    early = run("fepc-freeze-gsc", 3.0, scheme__e_fix_deg=10.0).column("ctrl.switch_time")[-1]
    late = run("fepc-freeze-gsc", 3.0, scheme__e_fix_deg=1.0).column("ctrl.switch_time")[-1]
    assert early < late < 3.0


def test_scheme2_switches_only_after_the_joint_is_still(scheme_runs):
    trial = scheme_runs[("fepc-then-gsc", 0.1)]
    t_switch = trial.column("ctrl.switch_time")[-1]
    assert 0.2 < t_switch < 10.0
    t, speed = trial.time, np.degrees(np.abs(trial.column("velocity")))
    before = (t > t_switch - 0.2 + 0.011) & (t < t_switch - 0.011)
    assert np.all(speed[before] < 0.5)
    assert np.any(speed[t < t_switch - 0.2] >= 0.5)  # it moved before it was still
    on = trial.column("ctrl.segment")
    assert np.all(on[t < t_switch - 0.011] == 0) and np.all(on[t > t_switch + 0.011] == 1)
    longer = run("fepc-then-gsc", 10.0, scheme__still_time_s=1.0).column("ctrl.switch_time")[-1]
    assert longer > t_switch + 0.5


def test_error_only_gate_and_bands_follow_the_error():
    """gsc.gate_mode error (the first reading): the PID acts only while |e| <= gate_deg."""
    trial = run("epc-gsc", 5.0, gsc__gate_mode=ERROR_ONLY)
    # a row's signals come from the snapshot 1 ms before its angle: keep 0.3° off the thresholds
    err = np.abs(75.0 - trial.angle_deg)
    band, gate = trial.column("ctrl.band"), trial.column("ctrl.gate_open")
    far, mid, near = err > 5.3, (err < 4.7) & (err > 1.3), err < 0.7
    far[0] = False  # the first row is recorded before any compute
    assert far.any() and mid.any() and near.any()
    assert np.all(gate[far] == 0) and np.all(band[far] == 0)
    assert np.all(gate[mid] == 1) and np.all(band[mid] == 2)
    assert np.all(band[near] == 1)
    short = run("epc-gsc", 8.0, gsc__gate_mode=ERROR_ONLY, model_error__payload_kg=0.3)
    assert not short.column("ctrl.gate_open").any()  # 20° short: the error-only gate never opens
    assert 75.0 - short.final_angle_deg > 10.0
    ungated = run("epc-gsc", 5.0, gsc__gate_mode=UNGATED)
    assert np.all(ungated.column("ctrl.band")[1:] > 0)  # acting from the first step
    assert np.any(ungated.column("ctrl.band") == 3)  # the large band runs too


def test_settle_gate_engages_once_still_after_moving_and_stays_engaged():
    """An unknown payload leaves EPC 20° short: the joint stops, and 0.2 s later the PID engages
    in the large band, far outside gate_deg; it never disengages, and brings the arm in."""
    trial = run_trial(values(model_error__payload_kg=0.3), "epc-gsc", 20.0)
    t, gate, band = trial.time, trial.column("ctrl.gate_open"), trial.column("ctrl.band")
    speed, err = np.degrees(np.abs(trial.column("velocity"))), 75.0 - trial.angle_deg
    k = int(np.argmax(gate > 0))
    assert k > 0 and np.all(gate[k:] == 1) and np.all(band[k + 1:] > 0)
    assert err[k] > 10.0 and band[k + 1] == 3  # engaged far from the target: Table 1's large band
    hold = P.BY_NAME["gsc.still_time_s"].default
    before = (t >= t[k] - hold + 0.002) & (t < t[k])
    assert np.all(speed[before] < 0.5) and np.any(speed[t < t[k] - hold] >= 0.5)
    assert set(band[k + 1:].tolist()) == {1.0, 2.0, 3.0}
    assert abs(err[-1]) < 0.5


def test_arm_at_rest_before_it_moves_is_not_settled():
    """The gate alone, fed by hand: a joint at rest from the start (t = 0, or a new target) is
    not 'still after moving' however long it waits; once it has moved and stopped for the hold
    time, the gate opens, and only a re-arm shuts it."""
    from armlab.controllers.gsc import PidGate, Schedule

    gate = PidGate(Schedule.from_values(values()))
    far, slow, fast = math.radians(20.0), math.radians(0.2), math.radians(2.0)
    t = 0.0

    def feed(velocity, seconds):
        nonlocal t
        for _ in range(int(round(seconds / 0.001))):
            t += 0.001
            gate.update(far, velocity, t)
        return gate.open

    assert not feed(0.0, 1.0) and not feed(slow, 1.0)  # at rest from the start: shut
    assert not feed(fast, 0.05)  # moving
    assert not feed(0.0, 0.19)  # stopped, but not yet for the hold time
    assert feed(0.0, 0.02)
    assert feed(fast, 0.5) and feed(0.0, 0.01)  # latched while the arm moves again
    gate.rearm()
    assert not gate.open and not feed(0.0, 1.0)
    assert gate.update(math.radians(4.9), 0.0, t)  # within gate_deg: open at once


def test_set_target_rearms_the_gate_and_keeps_the_integrator():
    v = values(model_error__payload_kg=0.3)
    ctrl, sim = make_controller("epc-gsc"), ArmSim(plant_values(v))
    ctrl.reset(v)
    sim.reset(v["initial_deg"])
    for _ in range(6000):
        sim.step(*ctrl.compute(sim.snapshot()))
    assert ctrl.pid.gate.open and ctrl.pid.integral > 0.0
    learnt = ctrl.pid.integral
    ctrl.set_target(60.0)
    assert not ctrl.pid.gate.open and not ctrl.pid.gate.still.moved
    assert ctrl.pid.integral == learnt
    u = ctrl.compute(sim.snapshot())  # 15° from the new target, still: EPC's step alone
    assert u[0] == pytest.approx(ctrl.feedforward[0], abs=1e-12) and ctrl.pid.band == 0


def test_scheme1_hands_over_when_still_if_the_error_never_reaches_e_fix():
    trial = run_trial(values(model_error__payload_kg=0.4), "fepc-freeze-gsc", 30.0, record_every=EVERY)
    t_switch = trial.column("ctrl.switch_time")[-1]
    err = 75.0 - trial.angle_deg
    assert math.isfinite(t_switch)
    at = int(np.searchsorted(trial.time, t_switch))
    assert np.all(np.abs(err[: at + 1]) > P.BY_NAME["scheme.e_fix_deg"].default)
    assert abs(err[-1]) < 0.5


def test_predictor_knows_the_payload_but_not_the_unknown_one():
    base = solve_equilibrium(values()).activation[0]
    assert solve_equilibrium(values(model_error__payload_kg=0.5)).activation[0] == base
    assert solve_equilibrium(values(payload_kg=0.5)).activation[0] > base + 0.05
    # a predictor that believes the muscles 10% stronger asks for less activation
    assert solve_equilibrium(values(model_error__strength_pct=10.0)).activation[0] < base


# --- a new target mid-run -------------------------------------------------------------------


@pytest.mark.parametrize("name", ["epc", "epc-gsc", "fepc", "fepc-gsc", "fepc-freeze-gsc", "fepc-then-gsc"])
def test_set_target_equals_a_fresh_solve_at_the_new_target(name):
    from armlab.controllers import make_controller

    moved, fresh = make_controller(name), make_controller(name)
    moved.reset(values())
    moved.set_target(40.0)
    fresh.reset(values(target_deg=40.0))
    assert moved.feedforward == pytest.approx(fresh.feedforward, abs=1e-12)
    assert moved.target == pytest.approx(math.radians(40.0))
    if hasattr(fresh, "length_ref"):
        assert moved.length_ref == pytest.approx(fresh.length_ref, abs=1e-12)
    if hasattr(fresh, "clock"):  # the gated PID corrects toward the new target, within new bounds
        assert moved.clock.target == pytest.approx(fresh.clock.target, abs=1e-15)
        assert moved.pid.i_bounds == pytest.approx(fresh.pid.i_bounds, abs=1e-12)


def test_set_target_keeps_gsc_integrator_and_restarts_schemes():
    from armlab.controllers import make_controller

    v = values()
    sim = ArmSim(v)
    gsc, scheme = make_controller("epc-gsc"), make_controller("fepc-freeze-gsc")
    for c in (gsc, scheme):
        c.reset(v)
    sim.reset(v["initial_deg"])
    for _ in range(4000):  # long enough for the scheme to switch and the integrator to act
        snap = sim.snapshot()
        scheme.compute(snap)
        sim.step(*gsc.compute(snap))
    assert scheme.segment == 1 and gsc.pid.integral != 0.0
    learnt = gsc.pid.integral
    gsc.set_target(76.0)
    scheme.set_target(76.0)
    assert gsc.pid.integral == pytest.approx(learnt)
    assert scheme.segment == 0 and math.isnan(scheme.switch_time)


def test_unreachable_target_is_said_not_silent(capsys):
    import json

    from armlab.cli import main

    assert main(["run", "--controller", "epc", "--duration", "0.3", "--json",
                 "--set", "payload_kg=10", "--set", "target_deg=100"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["epc_reachable"] is False
    assert out["feedforward"]["flexor"] == pytest.approx(1.0)
    assert "cannot balance 100 deg" in out["message"]
    assert main(["run", "--controller", "epc", "--duration", "0.3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["epc_reachable"] is True and out["message"] == ""


def test_band_thresholds_must_be_ordered():
    from armlab.controllers import make_controller

    c = make_controller("epc-gsc")
    with pytest.raises(P.ParamError, match="gsc.threshold_small_deg=10 is above gsc.threshold_large_deg=5"):
        c.reset(values(gsc__threshold_small_deg=10.0))


def test_error_unit_reading_of_the_global_gain():
    """Read per degree (Table 1 literally) the PID does nothing; per micro-radian it acts."""
    finals = {}
    for units in (1e6, 180 / math.pi):
        t = run_trial(values(gsc__error_units_per_rad=units), "epc-gsc", 10.0, record_every=100)
        finals[units] = t.final_angle_deg
    epc = run_trial(values(), "epc", 10.0, record_every=100).final_angle_deg
    assert abs(finals[180 / math.pi] - epc) < 0.01
    assert abs(finals[1e6] - 75.0) < abs(epc - 75.0) - 0.5
