"""The stepped arm: static balance at rest, snapshot contents, divergence as an outcome."""

import math

import mujoco
import numpy as np
import pytest

from armlab import params as P
from armlab.sim import ArmSim, Snapshot
from armlab.trial import run_trial


def _static_net_torque(values, angle_deg, activations):
    """Muscle torque minus gravity torque with each fiber at rest at this pose (N·m)."""
    s = ArmSim(values)
    s.reset(angle_deg, activations)
    forces = [m.static_tendon_force(a, l) for m, a, l in zip(s.muscles, activations, s._lmt())]
    arms = s.moment_arms()
    return forces[0] * arms[0] + forces[1] * arms[1] - s.data.qfrc_bias[s.index.dof]


@pytest.mark.parametrize("u", [(0.2, 0.1), (0.3, 0.05), (0.15, 0.15), (0.25, 0.2), (0.4, 0.3)])
def test_fixed_excitations_come_to_rest_where_static_torques_balance(u):
    values = P.resolve({"constant.flexor": u[0], "constant.extensor": u[1], "initial_deg": 30})
    trial = run_trial(values, "constant", 16.0, record_every=50)
    assert not trial.diverged
    q = trial.final_angle_deg
    assert 1.0 < q < 129.0, "came to rest on a joint limit: pick excitations that balance inside"
    assert abs(trial.column("velocity")[-1]) < 0.01
    residual = _static_net_torque(values, q, u)
    # dry friction holds any pose whose net static torque is inside ±friction_loss
    assert abs(residual) <= values["friction_loss"] + 0.005


def test_without_friction_the_rest_pose_balances_exactly():
    u = (0.25, 0.1)
    values = P.resolve({"constant.flexor": u[0], "constant.extensor": u[1], "friction_loss": 0.0,
                        "initial_deg": 60})
    trial = run_trial(values, "constant", 15.0, record_every=10)
    assert abs(_static_net_torque(values, trial.final_angle_deg, u)) < 0.01


def test_snapshot_has_everything_a_plot_needs():
    s = ArmSim()
    s.reset(75, (0.25, 0.1))
    for _ in range(50):
        s.step(0.25, 0.1)
    snap = s.snapshot()
    assert snap.time == pytest.approx(0.05)
    assert snap.excitation == (0.25, 0.1)
    assert snap.fiber_length_norm[0] == pytest.approx(snap.fiber_length[0] / 0.0858)
    assert snap.fiber_velocity_norm[1] == pytest.approx(snap.fiber_velocity[1] / (10 * 0.134))
    assert snap.moment_arm == pytest.approx((0.02, -0.02), abs=1e-9)
    assert all(f > 0 for f in snap.tendon_force)
    # tendon + projected fiber = musculotendon length
    for i in range(2):
        proj = snap.fiber_length[i] * math.cos(snap.pennation[i])
        assert snap.tendon_length[i] + proj == pytest.approx(snap.musculotendon_length[i], abs=1e-12)
    assert len(snap.row()) == len(Snapshot.columns()) == len(Snapshot.units())
    assert "activation.flexor" in Snapshot.columns() and "tendon_force.extensor" in Snapshot.columns()
    # built positionally from held views: each field is what MjData and the muscles hold now
    d, ix = s.data, s.index
    assert (snap.time, snap.angle, snap.velocity) == (d.time, d.qpos[ix.qpos], d.qvel[ix.dof])
    assert snap.musculotendon_length == tuple(d.ten_length[list(ix.tendons)])
    assert snap.activation == tuple(s.act) and snap.fiber_length == tuple(s.lm)
    assert snap.tendon_force == (s._eval_f.tendon_force, s._eval_e.tendon_force)
    assert snap.moment_arm == s.moment_arms()
    assert all(type(x) is float for x in snap.row())  # no numpy scalars in the hot path's values


def test_tendon_force_drives_the_joint():
    """The torque MuJoCo applies equals tendon force × moment arm."""
    s = ArmSim()
    s.reset(75, (0.3, 0.1))
    s.step(0.3, 0.1)
    snap = s.snapshot()
    s.step(0.3, 0.1)
    torque = s.data.qfrc_actuator[s.index.dof]
    expected = snap.tendon_force[0] * 0.02 - snap.tendon_force[1] * 0.02
    assert torque == pytest.approx(expected, rel=1e-9)


def test_non_finite_state_ends_the_run_as_diverged():
    s = ArmSim()
    s.reset(75, (0.25, 0.1))
    for _ in range(20):
        assert s.step(0.25, 0.1)
    s.data.qvel[s.index.dof] = np.nan
    assert s.step(0.25, 0.1) is False
    assert s.diverged and "non-finite" in s.message
    t = s.time
    assert s.step(0.25, 0.1) is False and s.time == t  # stays stopped until reset
    s.reset(75)
    assert not s.diverged and s.step(0.25, 0.1)


def test_angle_outside_the_joint_range_is_diverged():
    s = ArmSim()
    s.reset(75)
    s.data.qpos[s.index.qpos] = math.radians(150)
    mujoco.mj_forward(s.model, s.data)
    s._evaluate()
    assert s.step(0.25, 0.1) is False
    assert "left its range" in s.message and "[0, 130]" in s.message


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_excitation_is_diverged_not_clipped(bad):
    s = ArmSim()
    assert s.step(bad, 0.1) is False
    assert "non-finite excitation" in s.message
    s.reset(75)
    assert s.step(0.1, bad) is False


def test_excitations_are_clipped_to_unit_range():
    s = ArmSim()
    s.step(3.0, -1.0)
    assert s.snapshot().excitation == (1.0, 0.0)


def test_reset_starts_from_rest_in_equilibrium():
    s = ArmSim()
    s.reset(75, (0.3, 0.1))
    snap = s.snapshot()
    assert snap.angle_deg == pytest.approx(75)
    assert snap.velocity == 0.0
    assert max(abs(v) for v in snap.fiber_velocity) < 1e-9


@pytest.mark.parametrize("u_flexor", [0.4, 0.6, 1.0])
def test_stretched_antagonist_at_minimum_activation_does_not_chatter(u_flexor):
    """At a ≈ 0.01 the fiber ODE is stiff; explicit Euler made the force flip every step here
    (and braked the arm at 47° instead of letting it reach the limit)."""
    values = P.resolve({"constant.flexor": u_flexor, "constant.extensor": 0.01, "initial_deg": 10})
    trial = run_trial(values, "constant", 1.0)
    force = trial.column("tendon_force.extensor")
    d = np.diff(force)
    # once the arm rests at its limit the force is constant to rounding (1e-11 N steps of
    # either sign); chatter flips steps of newtons
    d = d[np.abs(d) > 1e-6]
    reversals = int(np.sum(np.sign(d[1:]) != np.sign(d[:-1])))
    assert reversals < 0.01 * len(d)
    assert trial.final_angle_deg > 120.0  # nothing holds the arm back from full flexion


def _extreme_values():
    for p in P.PARAMS:
        for v in (p.lo, p.hi):
            yield p.name, v


@pytest.mark.parametrize("name, value", list(_extreme_values()))
def test_any_allowed_value_mid_run_simulates_or_diverges_with_a_message(name, value):
    s = ArmSim()
    s.reset(75, (0.25, 0.1))
    for _ in range(50):
        s.step(0.25, 0.1)
    s.configure(P.resolve({name: value}))
    for _ in range(300):
        if not s.step(0.3, 0.1):
            break
    assert s.diverged == bool(s.message)
    snap = s.snapshot()
    if not s.diverged:
        assert all(math.isfinite(x) for x in snap.row())


def test_changed_muscle_restarts_its_fiber_at_rest():
    s = ArmSim()
    s.reset(75, (0.25, 0.1))
    for _ in range(50):
        s.step(0.25, 0.1)
    s.configure(P.resolve({"extensor.optimal_fiber_length": 0.01}))
    assert not s.diverged
    m = s.muscles[1]
    assert s.lm[1] < 3 * m.l0  # not the old muscle's 16 L0
    # at rest: the fiber neither shortens nor lengthens (brentq's length tolerance sets the floor)
    assert abs(s.snapshot().fiber_velocity_norm[1]) < 1e-6


def test_metrics_do_not_depend_on_how_the_trace_is_thinned():
    from armlab.metrics import trial_metrics

    v = P.resolve({})
    full = trial_metrics(run_trial(v, "fepc", 3.0, record_every=1))
    thin = trial_metrics(run_trial(v, "fepc", 3.0, record_every=300))
    assert thin == full


class _ExplodingSim(ArmSim):
    """Drives the state to a huge velocity at 0.5 s, so MuJoCo resets its data."""

    def step(self, u_f, u_e):
        if abs(self.time - 0.5) < 1e-9:
            self.data.qvel[self.index.dof] = 1e12
        return super().step(u_f, u_e)


def test_a_state_mujoco_reset_is_not_recorded_as_the_last_row():
    from armlab.metrics import trial_metrics

    v = P.resolve({})
    trial = run_trial(v, "epc", 2.0, sim=_ExplodingSim(v))
    assert trial.diverged and "reset it" in trial.message
    assert trial.time[-1] == pytest.approx(0.5)  # no t = 0 row after the failure
    m = trial_metrics(trial)
    assert m["final_angle_deg"] == pytest.approx(trial.angle_deg[-1])
    assert m["final_angle_deg"] > 10.0  # where the arm was, not MuJoCo's reset pose
