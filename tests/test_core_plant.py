"""The elbow MJCF: geometry, mass, the naming contract and run-time plant parameters."""

import math
import re

import mujoco
import numpy as np
import pytest

from armlab import params as P
from armlab.plant import DEFAULT_MODEL, ModelError, load_model
from armlab.sim import ArmSim


def _pose(sim, deg):
    sim.data.qpos[sim.index.qpos] = math.radians(deg)
    sim.data.qvel[:] = 0
    mujoco.mj_forward(sim.model, sim.data)


@pytest.fixture(scope="module")
def sim():
    return ArmSim()


@pytest.mark.parametrize("deg", [0, 10, 30, 45, 60, 75, 90, 110, 130])
def test_moment_arms_are_two_centimetres(sim, deg):
    _pose(sim, deg)
    flexor, extensor = sim.moment_arms()
    assert flexor == pytest.approx(0.020, abs=1e-6)
    assert extensor == pytest.approx(-0.020, abs=1e-6)


def test_moment_arm_agrees_with_length_change(sim):
    """Check the Jacobian against finite differences of the wrapped path itself."""
    for deg in np.linspace(2, 128, 10):
        lengths = []
        for d in (deg - 0.5, deg + 0.5):
            _pose(sim, d)
            lengths.append(sim.data.ten_length[list(sim.index.tendons)].copy())
        dl = (lengths[1] - lengths[0]) / math.radians(1.0)
        assert -dl[0] == pytest.approx(0.020, abs=1e-5)
        assert -dl[1] == pytest.approx(-0.020, abs=1e-5)


def test_musculotendon_lengths_at_75(sim):
    _pose(sim, 75)
    lf, le = sim.data.ten_length[list(sim.index.tendons)]
    assert lf == pytest.approx(0.1280, abs=5e-5)
    assert le == pytest.approx(0.3071, abs=5e-5)


def test_gravity_torque_at_75(sim):
    _pose(sim, 75)
    assert sim.data.qfrc_bias[sim.index.dof] == pytest.approx(2.636, abs=3e-3)
    for deg in (20, 50, 100):
        _pose(sim, deg)
        assert sim.data.qfrc_bias[sim.index.dof] == pytest.approx(
            2.6376 * math.sin(math.radians(deg)) / math.sin(math.radians(75)), rel=1e-3)


def test_model_constants():
    model, index = load_model()
    assert model.opt.timestep == 0.001
    assert model.dof_frictionloss[index.dof] == pytest.approx(0.1)
    assert np.degrees(index.range_rad) == pytest.approx((0.0, 130.0))
    named = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(model.ngeom)}
    assert {"upper_arm", "forearm", "hand", "pulley", "payload"} <= named


def test_payload_is_set_by_changing_the_model():
    base = ArmSim(P.resolve({}))
    heavy = ArmSim(P.resolve({"payload_kg": 2.0}))
    for s in (base, heavy):
        _pose(s, 75)
    extra = heavy.data.qfrc_bias[heavy.index.dof] - base.data.qfrc_bias[base.index.dof]
    arm = -heavy.model.body_pos[heavy.index.payload_body][2]  # hand distance from the elbow
    assert extra == pytest.approx(2.0 * 9.80665 * arm * math.sin(math.radians(75)), rel=1e-6)
    assert heavy.model.body_mass[heavy.index.payload_body] == pytest.approx(2.0)
    # configure() mid-run changes the same model
    base.configure(P.resolve({"payload_kg": 2.0, "friction_loss": 0.3}))
    assert base.model.body_mass[base.index.payload_body] == pytest.approx(2.0)
    assert base.model.dof_frictionloss[base.index.dof] == pytest.approx(0.3)


def test_another_mjcf_with_the_same_naming(tmp_path):
    """Actuators declared in the other order, geoms renamed: found through actuator_trnid."""
    xml = DEFAULT_MODEL.read_text()
    block = re.search(r"<actuator>(.*)</actuator>", xml, re.S).group(1)
    lines = [ln for ln in block.strip().splitlines()]
    xml = xml.replace(block, "\n" + "\n".join(reversed(lines)) + "\n")
    xml = xml.replace('name="hand"', 'name="gripper"')
    path = tmp_path / "other.xml"
    path.write_text(xml)
    v = P.resolve({"constant.flexor": 0.3, "constant.extensor": 0.1, "initial_deg": 40})
    a, b = ArmSim(v), ArmSim(v, path)
    assert b.index.actuators == (1, 0)
    for s in (a, b):
        s.reset(40)
        for _ in range(500):
            s.step(0.3, 0.1)
    assert b.angle == pytest.approx(a.angle, abs=1e-12)


def test_wrong_model_path_is_one_line(tmp_path):
    with pytest.raises(ModelError, match="not found") as e:
        load_model(tmp_path / "missing.xml")
    assert "\n" not in str(e.value)
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><geom type='sphere'/></body>")
    with pytest.raises(ModelError, match="cannot compile") as e:
        load_model(bad)
    assert "\n" not in str(e.value) and str(bad) in str(e.value)


def test_model_without_the_named_parts(tmp_path):
    path = tmp_path / "none.xml"
    xml = DEFAULT_MODEL.read_text().replace('<spatial name="extensor"', '<spatial name="triceps"')
    path.write_text(xml.replace('tendon="extensor"', 'tendon="triceps"'))
    with pytest.raises(ModelError, match="no tendon named 'extensor'"):
        load_model(path)
