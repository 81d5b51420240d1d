"""The batch engine: many arms together agree with single runs of the same trials."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from armlab import params as P
from armlab.batch import BatchSim
from armlab.batch_control import VECTORISED, _PerArm, batch_controller, run_batch
from armlab.controllers import CONTROLLERS
from armlab.controllers.schemes import FepcThenGsc
from armlab.metrics import KEYS, trial_metrics
from armlab.sim import ArmSim
from armlab.trial import run_trial


def _varied_values():
    """Arms that differ in plant and muscle parameters, so nothing is shared by accident."""
    out = []
    for i, (fric, payload, f0, vmax, penn) in enumerate([
        (0.1, 0.0, 987.26, 10.0, 0.0), (0.0, 0.5, 900.0, 14.0, 5.0),
        (0.3, 1.0, 1200.0, 8.0, 0.0), (0.05, 0.2, 987.26, 20.0, 10.0),
    ]):
        out.append(P.resolve({
            "friction_loss": fric, "payload_kg": payload, "flexor.max_isometric_force": f0,
            "flexor.max_contraction_velocity": vmax, "flexor.pennation_angle_deg": penn,
            "initial_deg": 20.0 + 10 * i, "antagonist_activation": 0.05 + 0.05 * i,
        }))
    return out


@pytest.mark.parametrize("physics_dt", [None, 2.5e-4])  # the model's 1 ms step; 4 sub-steps per 1 ms
def test_batched_and_single_steps_agree_in_every_state(physics_dt):
    """One stepping scheme (armlab.stepping) on arrays and on floats: the same numbers."""
    values = _varied_values()
    u = np.array([[0.25, 0.1], [0.3, 0.2], [0.5, 0.1], [0.2, 0.15]])
    batch = BatchSim(values, physics_dt=physics_dt)
    batch.reset([v["initial_deg"] for v in values], u)
    singles = [ArmSim(v, physics_dt=physics_dt) for v in values]
    assert batch.substeps == singles[0].substeps == (1 if physics_dt is None else 4)
    for s, v, ui in zip(singles, values, u):
        s.reset(v["initial_deg"], tuple(ui))
    for k in range(1500):
        uk = u * (1.0 + 0.3 * math.sin(k / 100))  # excitations that keep changing
        batch.step(uk)
        for s, ui in zip(singles, uk):
            s.step(*ui)
    for i, s in enumerate(singles):
        assert batch.angle[i] == pytest.approx(s.angle, abs=1e-9)
        assert batch.velocity[i] == pytest.approx(float(s.data.qvel[0]), abs=1e-9)
        assert batch.act[i] == pytest.approx(s.act, abs=1e-9)
        assert batch.lm[i] == pytest.approx(s.lm, abs=1e-9)
        snap = s.snapshot()
        assert batch.eval[0][i] == pytest.approx(snap.tendon_force, abs=1e-7)
        assert batch.eval[1][i] == pytest.approx(snap.fiber_velocity, abs=1e-9)
        for field, scalar in zip(batch.eval._fields, zip(s._eval_f, s._eval_e)):  # the slopes too
            assert getattr(batch.eval, field)[i] == pytest.approx(scalar, rel=1e-7, abs=1e-9), field
    assert batch.time == pytest.approx(singles[0].time, abs=1e-12)


ALL_CONTROLLERS = ["constant", "epc", "fepc", "epc-gsc", "fepc-gsc", "fepc-freeze-gsc", "fepc-then-gsc"]
GSC_SIGNALS = ("band", "gate_open", "p", "i", "d")
TRIAL_S = 1.5


def _gsc_values():
    """Three varied arms with their own GSC and scheme parameters. The last two gate wider than
    the large-error threshold, so the large band runs too. In 1.5 s scheme 1 switches at a
    different time in each arm. Scheme 2 never switches in the first, late in the second, and in
    the third (4 ms of stillness) at the turn after the initial sag — at the very start instead
    if the rule that the joint must have moved first were lost."""
    extra = [
        {},
        {"gsc.gate_deg": 8.0, "gsc.medium.ki": 1.6, "scheme.e_fix_deg": 3.0, "scheme.still_time_s": 0.1},
        {"gsc.gate_deg": 12.0, "gsc.threshold_small_deg": 0.5, "gsc.global_gain": 2.4e-7,
         "scheme.e_fix_deg": 8.0, "scheme.still_deg_s": 5.0, "scheme.still_time_s": 0.004},
    ]
    return [P.resolve(v, e) for v, e in zip(_varied_values()[:3], extra)]


def _assert_gsc_exercised(signals):
    """The trial opened the gate, moved between bands and (schemes) switched per arm, so a wrong
    gate, band, integrator or switch would show. ``signals`` maps name to (T, N)."""
    if "band" not in signals:
        return
    band = signals["band"]
    assert signals["gate_open"].any(), "the gate never opened"
    assert any(len(set(band[:, i][band[:, i] > 0].tolist())) >= 2 for i in range(band.shape[1])), \
        "no arm changed band with the gate open"
    assert set(band[band > 0].tolist()) == {1, 2, 3}
    if "switch_time" in signals:
        final = signals["switch_time"][-1]
        switched = final[np.isfinite(final)]
        assert len(np.unique(switched)) == len(switched) >= 2, "the arms did not switch each at its own time"


@pytest.mark.parametrize("controller", ALL_CONTROLLERS)
def test_batched_trials_agree_with_run_trial(controller):
    values = _gsc_values()
    result = run_batch(values, controller, TRIAL_S)
    singles = []
    for i, v in enumerate(values):
        single = run_trial(v, controller, TRIAL_S)
        singles.append(single)
        assert np.max(np.abs(result["angle_deg"][:, i] - single.angle_deg)) < 1e-9
        _assert_same_metrics(result["metrics"][i], single)
    _assert_gsc_exercised({
        k: np.column_stack([s.column(f"ctrl.{k}") for s in singles])
        for k in (*GSC_SIGNALS, "switch_time") if f"ctrl.{k}" in singles[0].columns})


@pytest.mark.parametrize("controller", ALL_CONTROLLERS[3:])
def test_vectorised_gsc_state_follows_the_scalar_controllers_step_by_step(controller):
    """Fed the same batch state every step, the vectorised controller and the scalar ones give
    the same excitations and the same PID and scheme state in every arm."""
    values = _gsc_values()
    batched, scalar = batch_controller(controller, values)  # ``scalar`` is only read at build
    sim = BatchSim(values)
    sim.reset([v["initial_deg"] for v in values])
    trace = {}
    for _ in range(int(round(TRIAL_S / sim.dt))):
        ln, vn = sim.lm / sim.muscles.l0, sim.eval[1] / sim.muscles.vmax_ms
        q, qd = sim.angle, sim.velocity
        u = batched.compute(sim)
        want = np.array([c.compute(SimpleNamespace(
            time=sim.time, angle=float(q[i]), velocity=float(qd[i]),
            fiber_length_norm=tuple(ln[i]), fiber_velocity_norm=tuple(vn[i]))) for i, c in enumerate(scalar)])
        np.testing.assert_allclose(u, want, rtol=0, atol=1e-12)
        got = batched.signals()
        for k, x in got.items():
            ref = np.array([c.signals()[k] for c in scalar])
            np.testing.assert_allclose(x, ref, rtol=0, atol=1e-12, err_msg=k)
            trace.setdefault(k, []).append(x)
        sim.step(u)
    assert not sim.diverged.any()
    _assert_gsc_exercised({k: np.array(x) for k, x in trace.items()})


def test_every_controller_is_vectorised():
    values = _gsc_values()[:2]
    assert VECTORISED == set(CONTROLLERS) == set(ALL_CONTROLLERS)
    for name in ALL_CONTROLLERS:
        batched, _ = batch_controller(name, values)
        assert not isinstance(batched, _PerArm), name


def test_a_controller_without_a_batched_twin_runs_per_arm(monkeypatch):
    """A subclass may compute differently, so it gets the scalar fallback — which agrees too."""
    class Custom(FepcThenGsc):
        name = "custom-scheme"

    monkeypatch.setitem(CONTROLLERS, Custom.name, Custom)
    values = _gsc_values()[1:]
    assert isinstance(batch_controller(Custom.name, values)[0], _PerArm)
    result = run_batch(values, Custom.name, 0.5)
    for i, v in enumerate(values):
        assert np.max(np.abs(result["angle_deg"][:, i] - run_trial(v, Custom.name, 0.5).angle_deg)) < 1e-9


def test_one_diverging_arm_leaves_the_others_running():
    values = [P.defaults()] * 3
    batch = BatchSim(values)
    batch.reset([75.0] * 3, np.tile([0.25, 0.1], (3, 1)))
    ref = ArmSim(values[0])
    ref.reset(75.0, (0.25, 0.1))
    for k in range(300):
        if k == 100:
            batch.datas[1].qvel[0] = np.nan
        batch.step(np.tile([0.25, 0.1], (3, 1)))
        ref.step(0.25, 0.1)
    assert batch.diverged.tolist() == [False, True, False]
    assert "arm 1 diverged" in batch.message[1]
    assert batch.angle[0] == pytest.approx(ref.angle, abs=1e-12)
    assert batch.angle[2] == pytest.approx(ref.angle, abs=1e-12)


def _branches(m, a: float, lm: float, lmt: float) -> set[str]:
    """Which branches of ``MuscleModel.evaluate`` this state takes, from the curves of armlab.muscle."""
    from armlab import muscle as M

    capped = m.thickness > 0 and m.thickness / lm >= math.sin(M.MAX_PENNATION)
    cos_a = math.cos(M.pennation_angle(lm, m.thickness))
    strain = (lmt - lm * cos_a) / m.ls - 1.0
    tendon = "slack" if strain <= 0 else "toe" if strain <= m.toe else "linear"
    ln = lm / m.l0
    f = M.tendon_force_length(strain, m.strain0) / cos_a - M.passive_force_length(ln)
    afl = a * M.active_force_length(ln)
    fv = ("below 0" if f <= 0 else "past the eccentric limit" if f >= M._FV_UPPER * afl
          else "concentric" if f <= afl else "eccentric")
    return {"capped" if capped else "pennated" if m.thickness > 0 else "unpennated", tendon, fv}


def test_vectorised_muscle_math_equals_the_scalar_one():
    """Random states for both muscles, through every branch: the pennation cap (every other
    round the pennated fibers are at or inside their shortest length, where α is capped),
    slack, toe and linear tendon, and the force-velocity curve and both its extrapolations."""
    from armlab.batch import BatchMuscles
    from armlab.plant import muscle_models

    rng = np.random.default_rng(11)
    values = _varied_values()
    models = [muscle_models(v) for v in values]
    batch = BatchMuscles(models)
    seen = set()
    for r in range(50):
        a = rng.uniform(0.01, 1.0, (len(values), 2))
        frac = rng.uniform(0.0, 1.0, (len(values), 2))
        lm = np.array([[m.min_fiber_length + f * (1.7 * m.l0 - m.min_fiber_length)
                        for m, f in zip(pair, fr)] for pair, fr in zip(models, frac)])
        if r % 2:
            at_cap = np.array([[m.min_fiber_length if m.thickness > 0 else np.nan for m in pair] for pair in models])
            shrink = np.where(rng.uniform(size=lm.shape) < 0.5, 1.0, rng.uniform(0.95, 1.0, lm.shape))
            lm = np.where(np.isnan(at_cap), lm, at_cap * shrink)
        lmt = lm + np.array([[m.ls for m in pair] for pair in models]) * rng.uniform(0.9, 1.06, lm.shape)
        got = batch.evaluate(a, lm, lmt)
        for i, pair in enumerate(models):
            for j, m in enumerate(pair):
                want = m.evaluate(a[i, j], lm[i, j], lmt[i, j])
                seen |= _branches(m, a[i, j], lm[i, j], lmt[i, j])
                for k in range(5):
                    assert got[k][i, j] == pytest.approx(want[k], rel=1e-11, abs=1e-12), (k, i, j)
    assert seen == {"capped", "pennated", "unpennated", "slack", "toe", "linear", "below 0",
                    "past the eccentric limit", "concentric", "eccentric"}


def test_a_diverging_trial_has_the_same_metrics_batched_and_single():
    v = P.resolve({"flexor.max_isometric_force": 5000.0, "constant.flexor": 1.0, "constant.extensor": 0.0})
    single = run_trial(v, "constant", 1.0)
    assert single.diverged
    result = run_batch([v, P.resolve({})], "constant", 1.0)
    assert result["diverged"].tolist() == [True, False]
    _assert_same_metrics(result["metrics"][0], single)


def test_data_fields_read_and_write_each_arm_s_own_buffer():
    import mujoco

    from armlab.data_fields import DataFields
    from armlab.plant import load_model

    model, index = load_model()
    datas = [mujoco.MjData(model) for _ in range(5)]
    for i, d in enumerate(datas):
        d.qpos[index.qpos] = 0.1 * (i + 1)
        mujoco.mj_forward(model, d)
    fields = DataFields(datas, {"qpos": (index.qpos,), "ten_length": index.tendons, "ctrl": index.actuators})
    assert fields.get("qpos")[:, 0].tolist() == [d.qpos[index.qpos] for d in datas]
    assert fields.get("ten_length").tolist() == [list(d.ten_length[list(index.tendons)]) for d in datas]
    before = [(d.qpos.copy(), d.qvel.copy(), d.ten_length.copy()) for d in datas]
    forces = np.arange(10.0).reshape(5, 2) + 1.0
    fields.set("ctrl", forces)
    for d, f, (q, v, ten) in zip(datas, forces, before):
        assert d.ctrl[list(index.actuators)].tolist() == f.tolist()
        # nothing else in any arm's buffer moved
        assert (d.qpos == q).all() and (d.qvel == v).all() and (d.ten_length == ten).all()


def test_the_physics_only_model_steps_exactly_like_the_full_one():
    """The batch drops visual geoms, lights and cameras; masses and motion stay the same."""
    import mujoco

    from armlab.plant import load_model, load_physics_model

    full, index = load_model()
    lean, lean_index = load_physics_model()
    assert lean.ngeom < full.ngeom and lean.nlight == 0 and lean.ncam == 0
    assert lean_index.tendons == index.tendons and lean_index.actuators == index.actuators
    runs = []
    for m in (full, lean):
        d = mujoco.MjData(m)
        d.qpos[index.qpos] = math.radians(40.0)
        mujoco.mj_forward(m, d)
        trace = []
        for k in range(2000):
            d.ctrl[list(index.actuators)] = (60.0 + 20.0 * math.sin(k / 50), 25.0)
            mujoco.mj_step2(m, d)
            mujoco.mj_step1(m, d)
            trace.append((d.qpos[index.qpos], *d.ten_length[list(index.tendons)]))
        runs.append(np.array(trace))
    assert np.ptp(runs[0][:, 0]) > 0.1  # the arm moved
    assert np.array_equal(runs[0], runs[1])
    assert mujoco.MjData(lean).nbuffer < mujoco.MjData(full).nbuffer


def test_a_diverged_arm_keeps_its_state_visible_instead_of_being_reset():
    """MuJoCo's auto-reset is off in the batch, so a blown-up arm shows its non-finite state."""
    values = [P.defaults()] * 2
    batch = BatchSim(values)
    batch.reset([75.0] * 2, np.tile([0.25, 0.1], (2, 1)))
    batch.datas[0].qvel[0] = np.inf
    batch.step(np.tile([0.25, 0.1], (2, 1)))
    assert batch.diverged.tolist() == [True, False]
    assert not np.isfinite(batch.datas[0].qpos[0]) and batch.datas[0].time > 0
    assert "non-finite state" in batch.message[0]


def _assert_same_metrics(batched: dict, single):
    m = trial_metrics(single)
    assert set(batched) == set(KEYS) | {"diverged"}  # every metric, none dropped
    for key, value in batched.items():
        if value is None or isinstance(value, bool):
            assert m[key] == value, key
        else:
            assert value == pytest.approx(m[key], abs=1e-9), key


def test_an_arm_that_cannot_start_from_rest_diverges_alone_as_in_a_single_trial(tmp_path):
    """On a 1.5 m extensor path a 1 cm fiber has no static equilibrium (its passive force
    overflows): ``ArmSim.reset`` ends that trial as diverged; the batch must end that arm
    only, not raise for all of them."""
    from armlab.plant import DEFAULT_MODEL

    origin = 'name="extensor_origin" pos="-0.02 0 0.26394"'
    xml = DEFAULT_MODEL.read_text()
    assert origin in xml
    path = tmp_path / "long_extensor.xml"
    path.write_text(xml.replace(origin, 'name="extensor_origin" pos="-0.02 0 1.5"'))
    bad = P.resolve({"extensor.optimal_fiber_length": 0.01})
    good = P.resolve({"extensor.max_isometric_force": 0.0})  # else this path pulls it out of range
    single = run_trial(bad, "constant", 0.2, path)
    assert single.diverged and "cannot start from rest" in single.message
    result = run_batch([bad, good], "constant", 0.2, path)
    assert result["diverged"].tolist() == [True, False]
    assert "cannot start from rest" in result["messages"][0] and result["messages"][1] == ""
    _assert_same_metrics(result["metrics"][0], single)
    assert np.max(np.abs(result["angle_deg"][:, 1] - run_trial(good, "constant", 0.2, path).angle_deg)) < 1e-9


def test_a_non_finite_excitation_ends_that_arm_before_it_steps(monkeypatch):
    """As ``ArmSim.step``: NaN or ±inf from a controller is a divergence, never clipped to
    [0, 1], and the arm is not stepped with it."""
    from armlab.controllers.fepc import FepcController

    class Faulty(FepcController):  # no batched twin: runs per arm
        name = "faulty"

        def compute(self, snap):
            u = super().compute(snap)
            bad = {0.1: math.inf, 0.15: math.nan, 0.2: -math.inf}.get(round(self.a_ant, 2))
            return (u[0], bad) if bad is not None and snap.time >= 0.1 else u

    monkeypatch.setitem(CONTROLLERS, Faulty.name, Faulty)
    values = _varied_values()  # a_ant 0.05 (never faulty), 0.1, 0.15, 0.2
    result = run_batch(values, Faulty.name, 0.3)
    assert result["diverged"].tolist() == [False, True, True, True]
    for i, v in enumerate(values):
        single = run_trial(v, Faulty.name, 0.3)
        assert single.diverged == (i > 0)
        _assert_same_metrics(result["metrics"][i], single)
        if i:
            assert "non-finite excitation" in result["messages"][i] and "t=0.100" in result["messages"][i]
    assert np.max(np.abs(result["angle_deg"][:, 0] - run_trial(values[0], Faulty.name, 0.3).angle_deg)) < 1e-9


def test_a_diverged_arm_is_frozen_where_it_failed():
    """After its divergence an arm's muscle state and its MjData stay as they were."""
    values = [P.defaults()] * 2
    batch = BatchSim(values)
    u = np.tile([0.25, 0.1], (2, 1))
    batch.reset([75.0] * 2, u)
    for _ in range(50):
        batch.step(u)
    batch.datas[1].qvel[0] = np.nan
    batch.step(u)
    assert batch.diverged.tolist() == [False, True]
    act, lm, qpos, time = batch.act[1].copy(), batch.lm[1].copy(), batch.datas[1].qpos.copy(), batch.datas[1].time
    for _ in range(20):
        batch.step(u * 2.0)
    np.testing.assert_array_equal(batch.act[1], act)
    np.testing.assert_array_equal(batch.lm[1], lm)
    np.testing.assert_array_equal(batch.datas[1].qpos, qpos)
    assert batch.datas[1].time == time and batch.datas[0].time > time


def test_data_fields_refuse_what_is_not_an_element_of_a_float64_field():
    """An index past either end of a field, or a field of another type, would read and write
    memory outside it without an error: refused at construction."""
    import mujoco

    from armlab.data_fields import DataFields
    from armlab.plant import load_model

    model, index = load_model()
    datas = [mujoco.MjData(model) for _ in range(3)]
    for cols in [(-1,), (model.nq,), (0, model.nq + 5)]:
        with pytest.raises(ValueError, match="qpos"):
            DataFields(datas, {"qpos": cols})
    with pytest.raises(ValueError, match="body_awake"):
        DataFields(datas, {"body_awake": (0,)})
    with pytest.raises(ValueError, match="xpos"):
        DataFields(datas, {"xpos": (0,)})
    assert DataFields(datas, {"qpos": (model.nq - 1,)}).get("qpos").shape == (3, 1)


def test_the_physics_only_model_falls_back_to_the_full_one_when_the_lean_one_cannot_be_built(
        tmp_path, monkeypatch):
    """A sensor that needs the camera stops the lean model from compiling; a spec that cannot
    be read at all falls back the same way."""
    import mujoco

    from armlab import plant
    from armlab.plant import DEFAULT_MODEL, load_model, load_physics_model

    path = tmp_path / "camera_sensor.xml"
    path.write_text(DEFAULT_MODEL.read_text().replace(
        "</actuator>", '</actuator><sensor><camprojection site="flexor_origin" camera="overview"/></sensor>'))
    full, _ = load_model(path)
    model, index = load_physics_model(path)
    assert model.ngeom == full.ngeom and model.ncam == 1 and index == load_model(path)[1]

    class Unreadable:
        @staticmethod
        def from_file(_path):
            raise ValueError("spec parser says no")

    monkeypatch.setattr(plant.mujoco, "MjSpec", Unreadable)
    model, _ = load_physics_model()
    assert model.ngeom == load_model()[0].ngeom
    assert isinstance(model, mujoco.MjModel)


@pytest.mark.parametrize("gated", [False, True])
def test_vectorised_pid_equals_the_scalar_one_through_the_gate_the_bands_and_the_integrator_bounds(gated):
    """Errors that sweep every band, shut the gate and hold one sign long enough to drive the
    integrator into both of its bounds (trials do not get there); ``gated``: each arm's PID runs
    only on some steps, as in the schemes before their switch."""
    values = _gsc_values()
    batched, scalar = batch_controller("epc-gsc", values)
    pid, n = batched.pid, len(values)
    rng = np.random.default_rng(5)
    at_bound = {"lo": np.zeros(n, bool), "hi": np.zeros(n, bool)}
    bands = set()
    for k in range(1200):
        sign = 1.0 if (k // 300) % 2 == 0 else -1.0
        e = np.radians(sign * rng.uniform(0.0, 14.0, n))
        e_dot, dt = rng.normal(0.0, 0.5, n), float(rng.uniform(0.0, 0.5))
        on = rng.uniform(size=n) < 0.7 if gated else None
        got = pid.update(e, e_dot, dt, on)
        want = [c.pid.update(e[i], e_dot[i], dt) if on is None or on[i] else 0.0 for i, c in enumerate(scalar)]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        ref = {key: np.array([c.pid.signals()[key] for c in scalar]) for key in GSC_SIGNALS}
        for key, x in pid.signals().items():
            np.testing.assert_allclose(x, ref[key], rtol=0, atol=1e-12, err_msg=key)
        at_bound["lo"] |= pid.integral == pid.lo
        at_bound["hi"] |= pid.integral == pid.hi
        bands |= set(pid.band.tolist())
    assert at_bound["lo"].any() and at_bound["hi"].any() and bands == {0, 1, 2, 3}
