"""The armlab elbow rebuilt in OpenSim 4.6, from the compiled MJCF, and run there (``armlab validate``).

What is copied, and from where:

- the forearm: one OpenSim body carrying the mass, centre of mass and full inertia tensor of
  MuJoCo's whole forearm subtree (forearm + payload, after :func:`apply_plant_params`);
- the elbow: a ``PinJoint`` on the MuJoCo hinge, gravity as in ``model.opt.gravity``;
- each muscle: a ``Thelen2003Muscle`` with armlab's parameters and curve constants, its path
  origin → ``WrapCylinder`` (the pulley, on the joint axis) → insertion, so that its length is
  MuJoCo's tendon length at every angle.

Coordinates. MuJoCo here is z-up with the hinge axis (0, −1, 0); OpenSim is y-up and a
``PinJoint`` turns about its frames' z. The map (x, y, z)_mj → (x, z, −y)_osim (a proper
rotation) sends the hinge axis to +z and gravity to −y, so the pin's coordinate is armlab's
angle, sign included. The pulley is axisymmetric and centred on the axis, so a cylinder fixed
to the ground (the upper arm does not move) is the same surface as MuJoCo's turning drum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from . import muscle as M
from .plant import MUSCLES, ModelError, PlantIndex, apply_plant_params, load_model, muscle_params

# Integrator of the reference solution: Simbody's error-controlled Runge–Kutta–Merson (explicit,
# 4th order) at an accuracy far below any difference worth reporting (1e-11 moves the angle by
# 2e-6 deg; CPodes at 1e-9 agrees to 1e-6 deg). It takes ~1000 steps per simulated second here.
INTEGRATOR = "RungeKuttaMerson"
ACCURACY = 1e-9

# Thelen2003Muscle properties set to the constants armlab.muscle uses — explicitly, not left to
# OpenSim's defaults (the same numbers today), so both solve the same equations. The tendon's
# toe constants (k_toe 3, F_toe 0.33) are fixed in OpenSim's code, not properties.
THELEN_CONSTANTS = {
    "KshapeActive": M.FL_SHAPE_GAMMA,
    "KshapePassive": M.PE_SHAPE_KPE,
    "FmaxMuscleStrain": M.PE_STRAIN_AT_F0,
    "Af": M.FV_AF,
    "Flen": M.FV_FLEN,
    "fv_linear_extrap_threshold": M.FV_LINEAR_THRESHOLD,
    "minimum_activation": M.MIN_ACTIVATION,
    "maximum_pennation_angle": M.MAX_PENNATION,
}

# rows: OpenSim axes in MuJoCo coordinates
MJ_TO_OSIM = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def to_osim(v) -> np.ndarray:
    return MJ_TO_OSIM @ np.asarray(v, dtype=float)


@dataclass(frozen=True)
class ArmGeometry:
    """What OpenSim needs of the compiled MJCF, already in OpenSim coordinates (m, kg, kg·m²).

    Positions on the forearm are relative to the joint, in the frame the forearm has at q = 0.
    """

    anchor: np.ndarray  # (3,) joint position in ground
    gravity: np.ndarray  # (3,) m/s²
    mass: float
    com: np.ndarray  # (3,) forearm subtree centre of mass
    inertia: np.ndarray  # (3, 3) about the COM
    origins: tuple[np.ndarray, np.ndarray]  # (flexor, extensor) in ground
    insertions: tuple[np.ndarray, np.ndarray]  # (flexor, extensor) on the forearm
    pulley_radius: float
    pulley_length: float
    wrap_side: tuple[str, str]  # OpenSim quadrant of each muscle's wrap, e.g. "-y"


def arm_geometry(model: mujoco.MjModel, index: PlantIndex) -> ArmGeometry:
    """Read the arm at q = 0 from a compiled model with the plant parameters already applied."""
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    mujoco.mj_forward(model, data)
    j = index.joint
    forearm = int(model.jnt_bodyid[j])
    anchor = data.xanchor[j].copy()
    if not np.allclose(to_osim(data.xaxis[j]), (0.0, 0.0, 1.0), atol=1e-9):
        raise ModelError(f"the hinge axis {data.xaxis[j]} is not (0, -1, 0); armlab validate maps that axis to OpenSim's z")

    # the forearm subtree as one rigid body, in world coordinates at q = 0
    bodies = [b for b in range(model.nbody) if _in_subtree(model, b, forearm)]
    masses = np.array([model.body_mass[b] for b in bodies])
    coms = np.array([data.xipos[b] for b in bodies])
    mass = float(masses.sum())
    com = (masses[:, None] * coms).sum(axis=0) / mass
    inertia = np.zeros((3, 3))
    for b, m, c in zip(bodies, masses, coms):
        r = data.ximat[b].reshape(3, 3)
        d = c - com
        inertia += r @ np.diag(model.body_inertia[b]) @ r.T + m * (d @ d * np.eye(3) - np.outer(d, d))

    origins, insertions, sides = [], [], []
    radius = length = 0.0
    for name, tendon in zip(MUSCLES, index.tendons):
        sites, wrap = _tendon_path(model, tendon, name)
        origin, insertion = sites
        if model.site_bodyid[origin] in bodies or model.site_bodyid[insertion] not in bodies:
            raise ModelError(f"tendon '{name}' must start on the upper arm and end on the forearm")
        geom, side_site = wrap
        if model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_CYLINDER:
            raise ModelError(f"tendon '{name}' must wrap a cylinder")
        centre = data.geom_xpos[geom] - anchor
        axis = data.geom_xmat[geom].reshape(3, 3)[:, 2]
        if np.linalg.norm(centre - (centre @ data.xaxis[j]) * data.xaxis[j]) > 1e-9 \
                or abs(abs(axis @ data.xaxis[j]) - 1.0) > 1e-9:
            raise ModelError(f"the pulley of tendon '{name}' is not centred on the joint axis")
        radius, length = float(model.geom_size[geom, 0]), 2.0 * float(model.geom_size[geom, 1])
        origins.append(to_osim(data.site_xpos[origin]))
        insertions.append(to_osim(data.site_xpos[insertion] - anchor))
        side = to_osim(data.site_xpos[side_site] - anchor)
        # MuJoCo's side sites sit just below the pulley: the wrap runs under it (OpenSim −y).
        # (OpenSim's default quadrant "all" wraps these paths differently: up to 6 cm longer or shorter)
        sides.append("-y" if side[1] < 0 else "+y")
    return ArmGeometry(
        anchor=to_osim(anchor),
        gravity=to_osim(model.opt.gravity),
        mass=mass,
        com=to_osim(com - anchor),
        inertia=MJ_TO_OSIM @ inertia @ MJ_TO_OSIM.T,
        origins=(origins[0], origins[1]),
        insertions=(insertions[0], insertions[1]),
        pulley_radius=radius,
        pulley_length=length,
        wrap_side=(sides[0], sides[1]),
    )


def _in_subtree(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False


def _tendon_path(model: mujoco.MjModel, tendon: int, name: str):
    """((origin site, insertion site), (wrap geom, side site)) of a site–geom–site tendon."""
    adr, num = model.tendon_adr[tendon], model.tendon_num[tendon]
    kinds = [int(model.wrap_type[k]) for k in range(adr, adr + num)]
    if kinds != [mujoco.mjtWrap.mjWRAP_SITE, mujoco.mjtWrap.mjWRAP_CYLINDER, mujoco.mjtWrap.mjWRAP_SITE]:
        raise ModelError(f"tendon '{name}' must be site, cylinder, site (armlab validate copies only that path)")
    return ((int(model.wrap_objid[adr]), int(model.wrap_objid[adr + 2])),
            (int(model.wrap_objid[adr + 1]), int(model.wrap_prm[adr + 1])))


def build_osim_model(geometry: ArmGeometry, values: dict[str, float]):
    """(OpenSim model, not yet initialised; its (flexor, extensor) muscles; the elbow coordinate).

    The handles are returned because, before ``initSystem``, ``Model.getMuscles()`` lists only
    the first muscle added (OpenSim 4.6)."""
    import opensim as osim

    model = osim.Model()
    model.setName("armlab_elbow")
    model.setGravity(osim.Vec3(*geometry.gravity))
    ground = model.getGround()
    i = geometry.inertia
    forearm = osim.Body("forearm", geometry.mass, osim.Vec3(*geometry.com),
                        osim.Inertia(i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]))
    model.addBody(forearm)
    elbow = osim.PinJoint("elbow", ground, osim.Vec3(*geometry.anchor), osim.Vec3(0, 0, 0),
                          forearm, osim.Vec3(0, 0, 0), osim.Vec3(0, 0, 0))
    q = elbow.upd_coordinates(0)
    q.setName("elbow_angle")
    q.setRangeMin(-math.pi)  # the range is not enforced; MuJoCo's soft limits are not copied
    q.setRangeMax(math.pi)
    model.addJoint(elbow)

    pulley = osim.WrapCylinder()
    pulley.setName("pulley")
    pulley.set_radius(geometry.pulley_radius)
    pulley.set_length(geometry.pulley_length)
    pulley.set_translation(osim.Vec3(*geometry.anchor))
    ground.addWrapObject(pulley)

    muscles = []
    for k, name in enumerate(MUSCLES):
        p = muscle_params(values, name)
        mus = osim.Thelen2003Muscle(name, p.max_isometric_force, p.optimal_fiber_length,
                                    p.tendon_slack_length, math.radians(p.pennation_angle_deg))
        mus.set_max_contraction_velocity(p.max_contraction_velocity)
        mus.set_FmaxTendonStrain(p.tendon_strain_at_max_force)
        mus.set_activation_time_constant(p.tau_act_s)
        mus.set_deactivation_time_constant(p.tau_deact_s)
        for prop, value in THELEN_CONSTANTS.items():
            getattr(mus, f"set_{prop}")(value)
        mus.addNewPathPoint(f"{name}_origin", ground, osim.Vec3(*geometry.origins[k]))
        mus.addNewPathPoint(f"{name}_insertion", forearm, osim.Vec3(*geometry.insertions[k]))
        mus.updGeometryPath().addPathWrap(pulley)
        model.addForce(mus)
        muscles.append(mus)
    # quadrants are properties of the wrap object, shared by both paths: check they agree
    if geometry.wrap_side[0] != geometry.wrap_side[1]:
        raise ModelError("the two tendons wrap the pulley on different sides; one WrapCylinder cannot")
    pulley.set_quadrant(geometry.wrap_side[0])
    return model, (muscles[0], muscles[1]), q


@dataclass(frozen=True)
class OsimRun:
    """An OpenSim forward simulation sampled at ``time``; pairs of columns are (flexor, extensor)."""

    time: np.ndarray  # (n,) s
    angle: np.ndarray  # (n,) rad
    tendon_force: np.ndarray  # (n, 2) N
    fiber_length: np.ndarray  # (n, 2) m
    activation: np.ndarray  # (n, 2)


class OsimArm:
    """The OpenSim twin of the arm for one set of plant values (``plant_values`` already applied).

    Each query builds a fresh OpenSim model (a few ms): a ``PrescribedController`` keeps a copy of
    the function it is given, so changing a ``Constant`` afterwards silently changes nothing.
    """

    def __init__(self, values: dict[str, float], model_path=None):
        import opensim as osim

        # Manager.integrate logs a block of [info] per call, and by default into ./opensim.log too
        if osim.Logger.getLevelString().lower() in ("trace", "debug", "info"):
            osim.Logger.setLevelString("warn")
        osim.Logger.removeFileSink()
        mj_model, index = load_model(model_path)
        apply_plant_params(mj_model, index, values)
        self.geometry = arm_geometry(mj_model, index)
        self.values = dict(values)

    def length_and_moment_arms(self, angles_rad) -> tuple[np.ndarray, np.ndarray]:
        """Musculotendon lengths (n, 2) m and moment arms (n, 2) m (flexion positive) at these angles."""
        model, muscles, coordinate = build_osim_model(self.geometry, self.values)
        state = model.initSystem()
        lengths, arms = [], []
        for q in angles_rad:
            coordinate.setValue(state, float(q))
            model.realizePosition(state)
            lengths.append([m.getLength(state) for m in muscles])
            arms.append([m.computeMomentArm(state, coordinate) for m in muscles])
        return np.array(lengths), np.array(arms)

    def gravity_and_inertia(self, angles_rad) -> tuple[np.ndarray, np.ndarray]:
        """At rest at these angles: the joint torque (n,) N·m that holds the forearm against
        gravity (inverse dynamics, muscles off) and the forearm's inertia about the pin (n,) kg·m²."""
        import opensim as osim

        model, muscles, coordinate = build_osim_model(self.geometry, self.values)
        for m in muscles:
            m.set_appliesForce(False)
        state = model.initSystem()
        solver = osim.InverseDynamicsSolver(model)
        mass_matrix = osim.Matrix()
        torque, inertia = [], []
        for q in angles_rad:
            coordinate.setValue(state, float(q))
            coordinate.setSpeedValue(state, 0.0)
            model.realizeVelocity(state)
            torque.append(solver.solve(state, osim.Vector(1, 0.0)).get(0))
            model.getMatterSubsystem().calcM(state, mass_matrix)
            inertia.append(mass_matrix.get(0, 0))
        return np.array(torque), np.array(inertia)

    def simulate(self, initial_rad: float, activation: tuple[float, float], excitation: tuple[float, float],
                 times: np.ndarray) -> OsimRun:
        """From rest at ``initial_rad`` with both fibers in static equilibrium at ``activation``,
        hold ``excitation`` constant and integrate, sampling exactly at ``times`` (s, from 0)."""
        import opensim as osim

        model, muscles, coordinate = build_osim_model(self.geometry, self.values)
        controller = osim.PrescribedController()
        controller.setName("constant_excitation")
        for m, u in zip(muscles, excitation):
            controller.addActuator(m)
            controller.prescribeControlForActuator(m.getName(), osim.Constant(float(u)))
        model.addController(controller)
        state = model.initSystem()
        coordinate.setValue(state, float(initial_rad))
        coordinate.setSpeedValue(state, 0.0)
        for m, a in zip(muscles, activation):
            m.setActivation(state, float(a))
        model.equilibrateMuscles(state)
        manager = osim.Manager(model)
        manager.setIntegratorMethod(getattr(osim.Manager, f"IntegratorMethod_{INTEGRATOR}"))
        manager.setIntegratorAccuracy(ACCURACY)
        manager.initialize(state)
        rows = []
        for t in times:
            # integrate() continues from where the last call stopped and ends exactly at t
            s = manager.integrate(float(t)) if t > 0 else state
            model.realizeDynamics(s)
            rows.append([s.getTime(), coordinate.getValue(s)]
                        + [m.getTendonForce(s) for m in muscles]
                        + [m.getFiberLength(s) for m in muscles]
                        + [m.getActivation(s) for m in muscles])
        r = np.array(rows)
        return OsimRun(time=r[:, 0], angle=r[:, 1], tendon_force=r[:, 2:4], fiber_length=r[:, 4:6],
                       activation=r[:, 6:8])
