"""The MuJoCo skeleton: load an MJCF that follows armlab's naming and apply plant parameters.

Naming contract: one hinge joint; spatial tendons ``flexor`` and ``extensor``; a ``motor`` on
each tendon (gear −1: positive ctrl pulls); optionally a body ``payload`` whose mass is set at
run time. Actuators are found through ``actuator_trnid``, never by order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco

from .muscle import MuscleModel, MuscleParams

MUSCLES = ("flexor", "extensor")
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "elbow.xml"
PAYLOAD_RADIUS = 0.035  # m; the payload is inertially a solid sphere of this radius


class ModelError(ValueError):
    """The MJCF cannot be used; the message is one line naming the file and what is wrong."""


def default_model_path() -> Path:
    """models/elbow.xml, from a source checkout or as installed beside the package."""
    installed = Path(__file__).resolve().parent / "models" / "elbow.xml"
    return DEFAULT_MODEL if DEFAULT_MODEL.exists() else installed


@dataclass(frozen=True)
class PlantIndex:
    """Where the parts armlab needs sit in a compiled model."""

    joint: int
    qpos: int
    dof: int
    tendons: tuple[int, int]  # (flexor, extensor) tendon ids
    actuators: tuple[int, int]  # motor ids driving those tendons
    payload_body: int  # -1 when the model has none
    range_rad: tuple[float, float]
    ten_j_entries: tuple[int, int]  # where ∂ℓ/∂q of each tendon sits in the sparse data.ten_J (−1: none)


def load_model(path: str | Path | None = None) -> tuple[mujoco.MjModel, PlantIndex]:
    path = Path(path) if path is not None else default_model_path()
    if not path.is_file():
        raise ModelError(f"model file not found: {path}")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # mujoco raises ValueError with a multi-line text
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{path}: cannot compile MJCF: {first}") from None
    return model, index_model(model, path)


_INERTIAL_FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_iquat", "dof_M0")


def load_physics_model(path: str | Path | None = None) -> tuple[mujoco.MjModel, PlantIndex]:
    """The model without what only rendering uses: visual geoms (MuJoCo's ``discardvisual``),
    lights and cameras. Its MjData is smaller, which counts when hundreds are stepped in turn
    and no longer fit the cache. MuJoCo infers inertia before it drops the geoms; should a
    body's mass or inertia still come out different, the full model is returned."""
    full, index = load_model(path)
    try:  # anything the spec route cannot read or rebuild (a sensor on a camera): the full model
        spec = mujoco.MjSpec.from_file(str(Path(path) if path is not None else default_model_path()))
        spec.compiler.discardvisual = True
        for element in [*spec.lights, *spec.cameras]:
            spec.delete(element)
        model = spec.compile()
    except Exception:
        return full, index
    same = all(getattr(model, f).shape == getattr(full, f).shape
               and (getattr(model, f) == getattr(full, f)).all() for f in _INERTIAL_FIELDS)
    return (model, index_model(model, path)) if same else (full, index)


def index_model(model: mujoco.MjModel, where: object = "model") -> PlantIndex:
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    if len(hinges) != 1:
        raise ModelError(f"{where}: expected exactly one hinge joint, found {len(hinges)}")
    joint = hinges[0]
    tendons = []
    for name in MUSCLES:
        tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, name)
        if tid < 0:
            raise ModelError(f"{where}: no tendon named '{name}'")
        tendons.append(tid)
    actuators = []
    for name, tid in zip(MUSCLES, tendons):
        found = [
            a for a in range(model.nu)
            if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_TENDON and model.actuator_trnid[a, 0] == tid
        ]
        if len(found) != 1:
            raise ModelError(f"{where}: expected one actuator on tendon '{name}', found {len(found)}")
        a = found[0]
        if model.actuator_gear[a, 0] >= 0:
            raise ModelError(f"{where}: actuator on tendon '{name}' needs a negative gear (a muscle pulls)")
        if model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE:
            raise ModelError(f"{where}: actuator on tendon '{name}' must be a plain motor, not a <muscle>")
        actuators.append(a)
    lo, hi = model.jnt_range[joint] if model.jnt_limited[joint] else (-math.pi, math.pi)
    dof = int(model.jnt_dofadr[joint])
    return PlantIndex(
        joint=joint,
        qpos=int(model.jnt_qposadr[joint]),
        dof=dof,
        tendons=(tendons[0], tendons[1]),
        actuators=(actuators[0], actuators[1]),
        payload_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "payload"),
        range_rad=(float(lo), float(hi)),
        ten_j_entries=(_jacobian_entry(model, tendons[0], dof), _jacobian_entry(model, tendons[1], dof)),
    )


def _jacobian_entry(model: mujoco.MjModel, tendon: int, dof: int) -> int:
    # ten_J is sparse in mujoco 4.x; its pattern is fixed by the model
    adr, nnz = model.ten_J_rowadr[tendon], model.ten_J_rownnz[tendon]
    for k in range(adr, adr + nnz):
        if model.ten_J_colind[k] == dof:
            return int(k)
    return -1


def moment_arms(data: mujoco.MjData, index: PlantIndex) -> tuple[float, float]:
    """−∂ℓ/∂q of the (flexor, extensor) tendons at the pose in ``data`` (m); positive flexes."""
    return moment_arms_of(data.ten_J, index.ten_j_entries)


def moment_arms_of(ten_j, entries: tuple[int, int]) -> tuple[float, float]:
    """:func:`moment_arms` from a held ``data.ten_J`` view and ``PlantIndex.ten_j_entries``."""
    kf, ke = entries
    return (-float(ten_j[kf]) if kf >= 0 else 0.0), (-float(ten_j[ke]) if ke >= 0 else 0.0)


def plant_values(values: dict[str, float]) -> dict[str, float]:
    """The parameters the simulated plant runs with: it also carries the payload that EPC's
    predictor is not told about (``model_error.payload_kg``)."""
    out = dict(values)
    out["payload_kg"] = values["payload_kg"] + values.get("model_error.payload_kg", 0.0)
    return out


def apply_plant_params(model: mujoco.MjModel, index: PlantIndex, values: dict[str, float]) -> None:
    """Write friction loss and payload mass into the model (not the XML)."""
    model.dof_frictionloss[index.dof] = values["friction_loss"]
    mass = values["payload_kg"]
    if index.payload_body < 0:
        if mass > 0:
            raise ModelError("payload_kg > 0 but the model has no body named 'payload'")
        return
    mass = max(mass, 1e-6)  # MuJoCo wants positive mass on a body; 1 mg is nothing here
    model.body_mass[index.payload_body] = mass
    model.body_inertia[index.payload_body] = 0.4 * mass * PAYLOAD_RADIUS**2
    data = mujoco.MjData(model)
    mujoco.mj_setConst(model, data)


def muscle_params(values: dict[str, float], muscle: str) -> MuscleParams:
    return MuscleParams(
        max_isometric_force=values[f"{muscle}.max_isometric_force"],
        optimal_fiber_length=values[f"{muscle}.optimal_fiber_length"],
        tendon_slack_length=values[f"{muscle}.tendon_slack_length"],
        pennation_angle_deg=values[f"{muscle}.pennation_angle_deg"],
        max_contraction_velocity=values[f"{muscle}.max_contraction_velocity"],
        tendon_strain_at_max_force=values[f"{muscle}.tendon_strain_at_max_force"],
        tau_act_s=values["tau_act_s"],
        tau_deact_s=values["tau_deact_s"],
    )


def muscle_models(values: dict[str, float]) -> tuple[MuscleModel, MuscleModel]:
    return MuscleModel(muscle_params(values, "flexor")), MuscleModel(muscle_params(values, "extensor"))
