"""``armlab validate``: armlab's arm against the same arm in OpenSim 4.6 (extra ``[validate]``).

Two checks. Geometry: musculotendon length and moment arm of each muscle over the joint's
range, MuJoCo against OpenSim's wrapped path. Dynamics: a set of cases whose excitations are
constant (the ``constant`` controller from several angles, EPC's step to (a*, a_ant) on the
physiological and the figure plants), each run by armlab as a normal trial and by OpenSim's
``Thelen2003Muscle`` integrated to a tight tolerance — the dt → 0 solution of the same
equations — and compared at armlab's recorded rows. armlab also runs at a 20× finer physics step (``--fine-dt``;
0 turns it off), which shows how much of the difference is armlab's time step.

Friction is 0 in every case: OpenSim has no simple equivalent of MuJoCo's ``frictionloss``.
OpenSim does not enforce the joint range either; a case that reaches MuJoCo's limits is flagged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from . import params as P
from .convergence import FINE_FACTOR
from .metrics import step_info
from .plant import MUSCLES, apply_plant_params, load_model, moment_arms, plant_values
from .presets import preset_values
from .progress import add_progress_flag, progress_bar
from .sim import CONTROL_PERIOD_S
from .trial import Trial, run_trial

GEOMETRY_ANGLES_DEG = tuple(range(0, 131, 5))
FINE_DT_S = CONTROL_PERIOD_S / FINE_FACTOR  # the fine step of armlab converge: 0.05 ms
NO_FRICTION = "friction_loss 0 in every case (OpenSim has no simple equivalent of MuJoCo's frictionloss)"


@dataclass(frozen=True)
class Case:
    """One dynamics comparison: a controller whose output is a constant step of excitations."""

    name: str
    controller: str  # "constant" or "epc"
    summary: str
    preset: str | None = None
    overrides: dict[str, float] = field(default_factory=dict)

    def values(self) -> dict[str, float]:
        layers = [preset_values(self.preset)] if self.preset else []
        return P.resolve(*layers, self.overrides, {"friction_loss": 0.0})


CASES: tuple[Case, ...] = (
    Case("constant-0", "constant", "arm26, constant (0.2, 0.1) from 0 deg", None, {"initial_deg": 0.0}),
    Case("constant-45", "constant", "arm26, constant (0.2, 0.1) from 45 deg", None, {"initial_deg": 45.0}),
    Case("constant-90", "constant", "arm26, constant (0.2, 0.1) from 90 deg", None, {"initial_deg": 90.0}),
    Case("constant-fig6-30", "constant", "fig6 plant, constant (0.35, 0.1) from 30 deg", "fig6",
         {"initial_deg": 30.0, "constant.flexor": 0.35}),
    Case("epc-arm26", "epc", "arm26, EPC 0 -> 75 deg", None, {"target_deg": 75.0}),
    Case("epc-fig6", "epc", "fig6 plant (the less damped plant, no friction), EPC 0 -> 75 deg", "fig6"),
    Case("epc-fig6-45", "epc", "fig6 plant, EPC 0 -> 45 deg, a_ant 0.2", "fig6",
         {"target_deg": 45.0, "antagonist_activation": 0.2}),
)


def case_by_name(name: str) -> Case:
    for c in CASES:
        if c.name == name:
            return c
    raise P.ParamError(f"unknown case '{name}'; choose from {', '.join(c.name for c in CASES)}")


# --- geometry ---------------------------------------------------------------------------------
def geometry_check(values: dict[str, float], model_path=None, angles_deg=GEOMETRY_ANGLES_DEG) -> dict:
    """MuJoCo and OpenSim at each angle: length (m) and moment arm (m) of each muscle, and the
    forearm's gravity torque (N·m) and inertia about the joint (kg·m², payload included)."""
    from .osim_arm import OsimArm

    model, index = load_model(model_path)
    apply_plant_params(model, index, values)
    data = mujoco.MjData(model)
    full_m = np.zeros((model.nv, model.nv))
    q = np.radians(np.asarray(angles_deg, dtype=float))
    mj_len, mj_arm, mj_grav, mj_inertia = [], [], [], []
    for angle in q:
        data.qpos[:] = 0.0
        data.qvel[:] = 0.0
        data.qpos[index.qpos] = angle
        mujoco.mj_forward(model, data)
        mj_len.append([float(data.ten_length[t]) for t in index.tendons])
        mj_arm.append(list(moment_arms(data, index)))
        mj_grav.append(float(data.qfrc_bias[index.dof]))  # at rest: gravity alone
        mujoco.mj_fullM(model, data, full_m)
        mj_inertia.append(float(full_m[index.dof, index.dof]))
    arm = OsimArm(values, model_path)
    os_len, os_arm = arm.length_and_moment_arms(q)
    os_grav, os_inertia = arm.gravity_and_inertia(q)
    mj_len, mj_arm = np.array(mj_len), np.array(mj_arm)
    mj_grav, mj_inertia = np.array(mj_grav), np.array(mj_inertia)
    rows = []
    for i, a in enumerate(angles_deg):
        row = {"angle_deg": float(a)}
        for k, m in enumerate(MUSCLES):
            row[f"length_m.{m}"] = float(mj_len[i, k])
            row[f"length_diff_m.{m}"] = float(mj_len[i, k] - os_len[i, k])
            row[f"moment_arm_m.{m}"] = float(mj_arm[i, k])
            row[f"moment_arm_diff_m.{m}"] = float(mj_arm[i, k] - os_arm[i, k])
        row["gravity_torque_Nm"] = float(mj_grav[i])
        row["gravity_torque_diff_Nm"] = float(mj_grav[i] - os_grav[i])
        row["inertia_diff_kgm2"] = float(mj_inertia[i] - os_inertia[i])
        rows.append(row)
    return {
        "payload_kg": values["payload_kg"],
        "inertia_kgm2": float(mj_inertia[0]),
        "rows": rows,
        "max_length_diff_m": float(np.max(np.abs(mj_len - os_len))),
        "max_moment_arm_diff_m": float(np.max(np.abs(mj_arm - os_arm))),
        "max_gravity_torque_diff_Nm": float(np.max(np.abs(mj_grav - os_grav))),
        "max_inertia_diff_kgm2": float(np.max(np.abs(mj_inertia - os_inertia))),
    }


# --- dynamics ---------------------------------------------------------------------------------
def constant_excitation(trial: Trial) -> tuple[float, float]:
    """The step of excitations a trial's controller held (its output after t = 0).

    OpenSim is given these as constants; a controller that changed its output mid-run cannot be
    replayed that way, so that is refused rather than compared wrongly."""
    u = np.column_stack([trial.column(f"excitation.{m}") for m in MUSCLES])[1:]
    if len(u) == 0 or np.ptp(u, axis=0).max() > 0.0:
        raise ValueError(f"controller '{trial.controller}' did not hold its excitations constant")
    return float(u[0, 0]), float(u[0, 1])


def compare(trial: Trial, reference, target_deg: float | None) -> dict:
    """Largest differences of an armlab trial from the OpenSim run sampled at its rows (up to
    armlab's last row, should it have diverged)."""
    t = trial.time
    n = min(len(t), len(reference.time))
    if n == 0 or np.max(np.abs(t[:n] - reference.time[:n])) > 1e-9:
        raise ValueError("armlab and OpenSim were sampled at different times")
    forces = np.column_stack([trial.column(f"tendon_force.{m}") for m in MUSCLES])[:n]
    angle = trial.angle_deg[:n]
    ref_angle = np.degrees(reference.angle[:n])
    lo, hi = angle.min(), angle.max()
    return {
        "max_angle_diff_deg": float(np.max(np.abs(angle - ref_angle))),
        "max_tendon_force_diff_N": {m: float(np.max(np.abs(forces[:, k] - reference.tendon_force[:n, k])))
                                    for k, m in enumerate(MUSCLES)},
        "final_angle_deg": float(angle[-1]),
        "overshoot_pct": overshoot(t[:n], angle, target_deg),
        "angle_range_deg": [float(lo), float(hi)],
        "diverged": trial.diverged,
    }


def overshoot(time_s, angle_deg, target_deg: float | None) -> float | None:
    """Overshoot (%) of the step from the first angle to the target — for a constant excitation,
    which has no target, to the run's own final angle."""
    target = float(angle_deg[-1]) if target_deg is None else target_deg
    return step_info(time_s, angle_deg, target, float(angle_deg[0]))["overshoot_pct"]


def run_case(case: Case, duration_s: float, model_path=None, fine_dt_s: float | None = FINE_DT_S) -> dict:
    """armlab (default step, optionally a fine step) against OpenSim for one case."""
    from .osim_arm import OsimArm

    values = case.values()
    trial = run_trial(values, case.controller, duration_s, model_path)
    excitation = constant_excitation(trial)
    start_activation = tuple(float(trial.column(f"activation.{m}")[0]) for m in MUSCLES)
    arm = OsimArm(plant_values(values), model_path)
    reference = arm.simulate(math.radians(values["initial_deg"]), start_activation, excitation, trial.time)
    target = values["target_deg"] if case.controller == "epc" else None
    start_lm = np.array([trial.column(f"fiber_length.{m}")[0] for m in MUSCLES])
    start_ft = np.array([trial.column(f"tendon_force.{m}")[0] for m in MUSCLES])
    out = {
        "case": case.name,
        "summary": case.summary,
        "controller": case.controller,
        "excitation": dict(zip(MUSCLES, excitation)),
        "initial_deg": values["initial_deg"],
        "start": {  # both start at rest, each fiber in static equilibrium: the same state?
            "activation": dict(zip(MUSCLES, start_activation)),
            "fiber_length_diff_m": float(np.max(np.abs(start_lm - reference.fiber_length[0]))),
            "tendon_force_diff_N": float(np.max(np.abs(start_ft - reference.tendon_force[0]))),
        },
        "opensim": {
            "final_angle_deg": float(np.degrees(reference.angle[-1])),
            "overshoot_pct": overshoot(reference.time, np.degrees(reference.angle), target),
        },
        "armlab": {"dt_s": _physics_dt(model_path), **compare(trial, reference, target)},
    }
    if fine_dt_s:
        fine = run_trial(values, case.controller, duration_s, model_path, physics_dt=fine_dt_s)
        out["armlab_fine"] = {"dt_s": fine_dt_s, **compare(fine, reference, target)}
    return out


def _physics_dt(model_path) -> float:
    return float(load_model(model_path)[0].opt.timestep)


def validate(cases=CASES, duration_s: float = 3.0, model_path=None, fine_dt_s: float | None = FINE_DT_S,
             advance=lambda n=1: None) -> dict:
    """Everything ``armlab validate --json`` prints; ``advance()`` after each case (progress)."""
    import opensim

    from . import osim_arm

    lo, hi = load_model(model_path)[1].range_rad
    return {
        "opensim_version": opensim.__version__,
        "integrator": {"method": osim_arm.INTEGRATOR, "accuracy": osim_arm.ACCURACY},
        "note": NO_FRICTION,
        "duration_s": duration_s,
        "joint_range_deg": [math.degrees(lo), math.degrees(hi)],  # MuJoCo's limits; OpenSim has none
        # on a figure plant, whose payload the gravity and inertia columns then include
        "geometry": geometry_check(plant_values(case_by_name("epc-fig6").values()), model_path),
        "cases": [_counted(run_case(c, duration_s, model_path, fine_dt_s), advance) for c in cases],
    }


def _counted(result: dict, advance) -> dict:
    advance(1)
    return result


# --- output -----------------------------------------------------------------------------------
def format_report(result: dict) -> str:
    g = result["geometry"]
    lines = [
        f"armlab vs OpenSim {result['opensim_version']} Thelen2003Muscle; OpenSim integrator "
        f"{result['integrator']['method']}, accuracy {result['integrator']['accuracy']:g}",
        f"note: {result['note']}",
        "",
        f"geometry and body (payload {g['payload_kg']:g} kg, inertia about the joint "
        f"{g['inertia_kgm2']:.6f} kg m^2): MuJoCo, and MuJoCo minus OpenSim (d), every 10 deg:",
        f"{'angle':>5} {'len flex m':>10} {'len ext m':>10} {'dlen flex':>9} {'dlen ext':>9} "
        f"{'r flex m':>8} {'r ext m':>8} {'dr flex':>8} {'dr ext':>8} {'grav N m':>8} {'dgrav':>8} {'dinertia':>8}",
    ]
    for row in g["rows"]:
        if row["angle_deg"] % 10 == 0 or row is g["rows"][-1]:
            lines.append(
                f"{row['angle_deg']:5.0f} {row['length_m.flexor']:10.6f} {row['length_m.extensor']:10.6f} "
                f"{row['length_diff_m.flexor']:9.1e} {row['length_diff_m.extensor']:9.1e} "
                f"{row['moment_arm_m.flexor']:8.5f} {row['moment_arm_m.extensor']:8.5f} "
                f"{row['moment_arm_diff_m.flexor']:8.1e} {row['moment_arm_diff_m.extensor']:8.1e} "
                f"{row['gravity_torque_Nm']:8.4f} {row['gravity_torque_diff_Nm']:8.1e} {row['inertia_diff_kgm2']:8.1e}")
    lines += [f"largest |difference| over {len(g['rows'])} angles (every 5 deg): length {g['max_length_diff_m']:.1e} m, "
              f"moment arm {g['max_moment_arm_diff_m']:.1e} m, gravity torque {g['max_gravity_torque_diff_Nm']:.1e} N m, "
              f"inertia {g['max_inertia_diff_kgm2']:.1e} kg m^2", "",
              f"dynamics, {result['duration_s']:g} s per case, compared at armlab's 1 ms rows:"]
    head = (f"{'case':<17} {'run':<14} {'max dq deg':>10} {'max dF flex N':>13} {'max dF ext N':>12} "
            f"{'overshoot %':>11} {'final deg':>9}")
    lines.append(head)
    for c in result["cases"]:
        lines.append(f"{c['case']:<17} {c['summary']}; u = ({c['excitation']['flexor']:.4f}, "
                     f"{c['excitation']['extensor']:.4f}); start: dlM {c['start']['fiber_length_diff_m']:.1e} m, "
                     f"dF {c['start']['tendon_force_diff_N']:.1e} N")
        lines.append(f"{'':<17} {'OpenSim':<14} {'':>10} {'':>13} {'':>12} "
                     f"{_pct(c['opensim']['overshoot_pct']):>11} {c['opensim']['final_angle_deg']:9.3f}")
        for key in ("armlab", "armlab_fine"):
            if key in c:
                r = c[key]
                (lo, hi), limits = r["angle_range_deg"], result["joint_range_deg"]
                flag = "  (reached MuJoCo's joint limit)" if lo < limits[0] or hi > limits[1] else ""
                flag += "  DIVERGED" if r["diverged"] else ""
                lines.append(
                    f"{'':<17} {'armlab ' + format(r['dt_s'] * 1e3, 'g') + ' ms':<14} {r['max_angle_diff_deg']:10.4f} "
                    f"{r['max_tendon_force_diff_N']['flexor']:13.4f} {r['max_tendon_force_diff_N']['extensor']:12.4f} "
                    f"{_pct(r['overshoot_pct']):>11} {r['final_angle_deg']:9.3f}{flag}")
    return "\n".join(lines)


def _pct(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def cmd_validate(args) -> int:
    from .cli import _fail

    if not (args.duration > 0 and math.isfinite(args.duration)):
        return _fail(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.fine_dt is not None and not (0 <= args.fine_dt < 1e-3):
        return _fail(f"--fine-dt must be 0 (off) or a step below 1 ms, got {args.fine_dt}")
    cases = tuple(case_by_name(n) for n in args.case) if args.case else CASES
    try:
        import opensim
    except ImportError as exc:
        return _fail(f"armlab validate needs OpenSim 4.6 (pip install 'armlab[validate]'): {exc}")
    if args.json:  # OpenSim's console log writes to stdout, which must hold the JSON alone
        opensim.Logger.setLevelString("error")
    from .cli import emit_json

    with progress_bar(len(cases), "validate", args.progress, unit="cases") as advance:
        result = validate(cases, args.duration, args.model, args.fine_dt or None, advance)
    if args.json:
        emit_json(args, result)
    else:
        print(format_report(result))
    return 0


def register_cli(subparsers) -> None:
    sub = subparsers.add_parser("validate", help="compare armlab with the same arm in OpenSim 4.6 (extra [validate])")
    sub.add_argument("--duration", type=float, default=3.0, help="simulated seconds per case (default 3)")
    sub.add_argument("--case", action="append", default=[], metavar="NAME",
                     help=f"run only this case (repeatable): {', '.join(c.name for c in CASES)}")
    sub.add_argument("--fine-dt", type=float, default=FINE_DT_S, metavar="S",
                     help=f"also run armlab at this physics step (default {FINE_DT_S:g} s; 0: skip)")
    sub.add_argument("--model", help="MJCF path (default: models/elbow.xml)")
    sub.add_argument("--json", action="store_true", help="print one JSON document")
    add_progress_flag(sub)
    sub.set_defaults(func=cmd_validate)
