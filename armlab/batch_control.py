"""Controllers across a batch of arms, and a batched trial.

The feedforward controllers (``constant``, ``epc``) and FEPC's reflex are vectorised; any other
controller runs as one scalar instance per arm fed with per-arm snapshots — slower, but the
same code as a single trial, so the results agree to rounding either way.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .batch import BatchSim
from .controllers import make_controller
from .controllers.epc import EpcController
from .plant import plant_values
from .controllers.fepc import FepcController
from .controllers.constant import ConstantController
from .metrics import step_info
from .muscle import MIN_ACTIVATION
from .sim import Snapshot

VECTORISED = {"constant", "epc", "fepc"}


class _Feedforward:
    """Output fixed per arm for the whole trial (constant, EPC)."""

    def __init__(self, ctrls):
        self.u = np.array([c.compute(None) for c in ctrls], dtype=float)

    def compute(self, sim: BatchSim) -> np.ndarray:
        return self.u


class _Fepc:
    """u = clip(a* + k_l·(l̃ − l̃*) + k_v·ṽ, 0.01, 1) for every arm and muscle at once."""

    def __init__(self, ctrls):
        self.ff = np.array([c.feedforward for c in ctrls], dtype=float)
        self.ref = np.array([c.length_ref for c in ctrls], dtype=float)
        self.k_l = np.array([[c.k_l] for c in ctrls])
        self.k_v = np.array([[c.k_v] for c in ctrls])

    def compute(self, sim: BatchSim) -> np.ndarray:
        ln = sim.lm / sim.muscles.l0
        vn = sim.eval[1] / sim.muscles.vmax_ms
        return np.clip(self.ff + self.k_l * (ln - self.ref) + self.k_v * vn, MIN_ACTIVATION, 1.0)


class _PerArm:
    """Scalar controllers, one per arm, fed with snapshots built from the batch arrays."""

    def __init__(self, ctrls):
        self.ctrls = ctrls

    def compute(self, sim: BatchSim) -> np.ndarray:
        return np.array([c.compute(s) for c, s in zip(self.ctrls, batch_snapshots(sim))], dtype=float)


def batch_snapshots(sim: BatchSim) -> list[Snapshot]:
    """A :class:`Snapshot` per arm, equal to what ``ArmSim.snapshot`` gives for the same state."""
    force, vel, penn, lt = (x.tolist() for x in sim.eval[:4])
    lm, act, u = sim.lm.tolist(), sim.act.tolist(), sim.u.tolist()
    l0, vmax = sim.muscles.l0.tolist(), sim.muscles.vmax_ms.tolist()
    lmt = sim._lmt().tolist()
    q, qd = sim.angle.tolist(), sim.velocity.tolist()
    arms = sim.moment_arms().tolist()
    out = []
    for i in range(sim.n):
        out.append(Snapshot(
            time=sim.time, angle=q[i], velocity=qd[i], excitation=tuple(u[i]),
            activation=tuple(act[i]), fiber_length=tuple(lm[i]),
            fiber_length_norm=(lm[i][0] / l0[i][0], lm[i][1] / l0[i][1]),
            fiber_velocity=tuple(vel[i]),
            fiber_velocity_norm=(vel[i][0] / vmax[i][0], vel[i][1] / vmax[i][1]),
            pennation=tuple(penn[i]), tendon_length=tuple(lt[i]), musculotendon_length=tuple(lmt[i]),
            tendon_force=tuple(force[i]), moment_arm=tuple(arms[i]),
        ))
    return out


def batch_controller(name: str, values: list[dict[str, float]], model_path=None):
    ctrls = []
    for v in values:
        c = make_controller(name)
        c.reset(v, model_path)
        ctrls.append(c)
    cls = type(ctrls[0])
    if cls in (ConstantController, EpcController):
        return _Feedforward(ctrls), ctrls
    if cls is FepcController:
        return _Fepc(ctrls), ctrls
    return _PerArm(ctrls), ctrls


def run_batch(values: list[dict[str, float]], controller: str, duration_s: float,
              model_path: str | Path | None = None) -> dict:
    """Run one trial per entry of ``values`` together. Returns time (T,), angle_deg (T, N),
    diverged (N,), messages, and the metrics of each arm (a list of dicts)."""
    sim = BatchSim([plant_values(v) for v in values], model_path)
    ctrl, scalar = batch_controller(controller, values, model_path)
    init = [c.initial_activation() for c in scalar]
    act = None if all(a is None for a in init) else np.array(
        [a if a is not None else (0.01, 0.01) for a in init], dtype=float)
    sim.reset(np.array([v["initial_deg"] for v in values]), act)
    steps = int(round(duration_s / sim.dt))
    time = np.empty(steps + 1)
    angle = np.empty((steps + 1, sim.n))
    time[0], angle[0] = 0.0, sim.angle
    last = steps
    end = np.full(sim.n, steps)  # a diverged arm's record ends where it failed
    for k in range(1, steps + 1):
        sim.step(ctrl.compute(sim))
        time[k], angle[k] = sim.time, sim.angle
        if sim.diverged.any():
            end[sim.diverged & (end == steps)] = k - 1
            if sim.diverged.all():
                last = k
                break
    time, angle = time[: last + 1], np.degrees(angle[: last + 1])
    metrics = []
    for i, v in enumerate(values):
        n = end[i] + 1
        m = step_info(time[:n], angle[:n, i], v["target_deg"], v["initial_deg"])
        if sim.diverged[i]:
            m["settling_time_s"] = m["settling_time_abs_s"] = None
        m["diverged"] = bool(sim.diverged[i])
        metrics.append({k: (None if isinstance(x, float) and not math.isfinite(x) else x)
                        for k, x in m.items()})
    return {"time": time, "angle_deg": angle, "diverged": sim.diverged.copy(),
            "messages": list(sim.message), "metrics": metrics}
