"""``armlab bench``: armlab's step against MuJoCo's native muscle on the same geometry.

Both are timed in one process, in interleaved blocks, from the same held pose, so machine noise
hits both alike; the figure is the median over blocks of microseconds per simulated step.
"""

from __future__ import annotations

import math
import re
import statistics
import time

import mujoco

from . import params as P
from .controllers import CONTROLLERS, make_controller
from .plant import default_model_path
from .sim import CONTROL_PERIOD_S, ArmSim

HOLD_DEG = 75.0  # pose both arms hold while timed: away from the joint limits


def native_muscle_model(values: dict[str, float]) -> mujoco.MjModel:
    """The elbow with MuJoCo's own ``<muscle>`` actuators in place of armlab's motors."""
    xml = default_model_path().read_text()
    muscles = "".join(
        f'<muscle name="{m}" tendon="{m}" force="{values[f"{m}.max_isometric_force"]}"'
        f' timeconst="{values["tau_act_s"]} {values["tau_deact_s"]}"/>'
        for m in ("flexor", "extensor")
    )
    xml = re.sub(r"<actuator>.*</actuator>", f"<actuator>{muscles}</actuator>", xml, flags=re.S)
    return mujoco.MjModel.from_xml_string(xml)


def _bisect_hold(end_angle_deg, iterations: int) -> float:
    """The flexor input in [0, 1] whose run ends at HOLD_DEG; ``end_angle_deg`` rises with it."""
    lo, hi = 0.0, 1.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if end_angle_deg(mid) < HOLD_DEG else (lo, mid)
    return 0.5 * (lo + hi)


def _native_hold_pose(model: mujoco.MjModel, data: mujoco.MjData, u: float, u_ext: float) -> None:
    mujoco.mj_resetData(model, data)
    data.qpos[0] = math.radians(HOLD_DEG)
    data.ctrl[:] = (u, u_ext)
    data.act[:] = (u, u_ext)


def _native_hold_ctrl(model: mujoco.MjModel, u_ext: float) -> float:
    """Flexor ctrl that holds the native arm near HOLD_DEG (bisection on a 1 s run)."""
    data = mujoco.MjData(model)

    def end_angle(u: float) -> float:
        _native_hold_pose(model, data, u, u_ext)
        for _ in range(1000):
            mujoco.mj_step(model, data)
        return math.degrees(data.qpos[0])

    return _bisect_hold(end_angle, 20)


def native_runner(values: dict[str, float]):
    """A function running n native-muscle steps from the held pose (the physical floor)."""
    native = native_muscle_model(values)
    data = mujoco.MjData(native)
    u_ext = values["antagonist_activation"]
    u_nat = _native_hold_ctrl(native, u_ext)

    def run(n: int) -> None:
        _native_hold_pose(native, data, u_nat, u_ext)
        step = mujoco.mj_step
        for _ in range(n):
            step(native, data)

    return run


def _time_block(fn, steps: int) -> float:
    t0 = time.perf_counter()
    fn(steps)
    return (time.perf_counter() - t0) / steps * 1e6


def measure(steps: int = 20000, rounds: int = 7, controllers: bool = True) -> dict:
    """Median µs per step of: native muscle, armlab step, and armlab + each controller."""
    values = P.resolve({"target_deg": HOLD_DEG, "initial_deg": HOLD_DEG})
    u_ext = values["antagonist_activation"]
    run_native = native_runner(values)
    sim = ArmSim(values)
    hold = _armlab_hold_excitation(sim, u_ext)

    def run_armlab(n: int) -> None:
        sim.reset(HOLD_DEG, hold)
        step = sim.step
        uf, ue = hold
        for _ in range(n):
            step(uf, ue)

    loops = {"native_us": run_native, "armlab_us": run_armlab}
    if controllers:
        for name in CONTROLLERS:
            loops[f"loop_us.{name}"] = _full_loop(sim, name, values)
    samples: dict[str, list[float]] = {k: [] for k in loops}
    for k, fn in loops.items():  # warm-up: caches, solver set-up
        fn(min(steps, 2000))
    for _ in range(rounds):
        for k, fn in loops.items():
            samples[k].append(_time_block(fn, steps))
    if sim.diverged:  # a stopped arm steps in no time: its figure would be meaningless
        raise RuntimeError(f"bench: the timed arm diverged ({sim.message})")
    out = {k: statistics.median(v) for k, v in samples.items()}
    # one armlab step is one 1 ms control period (sim.substeps physics steps); the native
    # model steps at its 1 ms timestep: per step and per simulated second are the same ratio
    per_s = 1.0 / (CONTROL_PERIOD_S * 1e3)  # µs per step → ms per simulated second
    result = {
        "native_us": round(out["native_us"], 3),
        "armlab_us": round(out["armlab_us"], 3),
        "ratio": round(out["armlab_us"] / out["native_us"], 3),
        "native_ms_per_sim_s": round(out["native_us"] * per_s, 3),
        "armlab_ms_per_sim_s": round(out["armlab_us"] * per_s, 3),
        "physics_dt_ms": sim.physics_dt * 1e3,
        "substeps": sim.substeps,
        "steps_per_block": steps,
        "rounds": rounds,
    }
    loop = {k.split(".", 1)[1]: round(v, 3) for k, v in out.items() if k.startswith("loop_us.")}
    if loop:
        heaviest = max(loop, key=loop.get)
        result["loop_us"] = loop
        result["heaviest_controller"] = heaviest
        result["heaviest_loop_us"] = loop[heaviest]
        result["heaviest_ratio"] = round(loop[heaviest] / out["native_us"], 3)
        result["loop_ms_per_sim_s"] = {k: round(v * per_s, 3) for k, v in loop.items()}
    return result


def _armlab_hold_excitation(sim: ArmSim, u_ext: float) -> tuple[float, float]:
    """Flexor excitation whose static torque holds HOLD_DEG: bisection on a 1 s run."""

    def end_angle(u: float) -> float:
        sim.reset(HOLD_DEG, (u, u_ext))
        for _ in range(1000):
            sim.step(u, u_ext)
        return sim.snapshot().angle_deg

    return _bisect_hold(end_angle, 16), u_ext


def _full_loop(sim: ArmSim, name: str, values: dict[str, float]):
    """Snapshot → controller → step, as a headless trial runs it."""
    ctrl = make_controller(name)

    def run(n: int) -> None:
        ctrl.reset(values)
        sim.reset(HOLD_DEG, ctrl.initial_activation())
        snapshot, step, compute = sim.snapshot, sim.step, ctrl.compute
        for _ in range(n):
            u = compute(snapshot())
            step(u[0], u[1])

    return run


def measure_batch(sizes: list[int], arm_steps: int = 100000, rounds: int = 5,
                  controller: str = "fepc") -> dict:
    """Per-arm µs per step of the batch engine for each size, beside the native floor.

    Each block runs ``arm_steps`` arm-steps in all (e.g. 390 steps of 256 arms), interleaved
    with a block of the native single-arm step. For the largest size two more loops show where
    the time goes: MuJoCo alone on the batch's MjData, and the batch driven by ``controller``
    (vectorised) as a sweep drives it.
    """
    import numpy as np

    from .batch import BatchSim
    from .batch_control import batch_controller

    values = P.resolve({"target_deg": HOLD_DEG, "initial_deg": HOLD_DEG})
    run_native = native_runner(values)
    hold = _armlab_hold_excitation(ArmSim(values), values["antagonist_activation"])

    batches = {n: BatchSim([values] * n) for n in sizes}
    u = {n: np.tile(hold, (n, 1)) for n in sizes}
    big = max(sizes)

    def run_batch(n: int):
        sim = batches[n]

        def run(arm_steps_: int) -> float:
            sim.reset(np.full(n, HOLD_DEG), u[n])  # not timed: a brentq per fiber
            t0 = time.perf_counter()
            for _ in range(max(1, arm_steps_ // n)):
                sim.step(u[n])
            return time.perf_counter() - t0

        return run

    def run_mujoco_only(arm_steps_: int) -> float:
        sim = batches[big]
        sim.reset(np.full(big, HOLD_DEG), u[big])
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        t0 = time.perf_counter()
        for _ in range(max(1, arm_steps_ // big)):
            for m, d in zip(sim.models, sim.datas):
                step2(m, d)
                step1(m, d)
        return time.perf_counter() - t0

    ctrl_sim = BatchSim([values] * big)
    ctrl, _ = batch_controller(controller, [values] * big)

    def run_controlled(arm_steps_: int) -> float:
        ctrl_sim.reset(np.full(big, HOLD_DEG), u[big])
        t0 = time.perf_counter()
        for _ in range(max(1, arm_steps_ // big)):
            ctrl_sim.step(ctrl.compute(ctrl_sim))
        return time.perf_counter() - t0

    loops = {"native": run_native, **{n: run_batch(n) for n in sizes},
             "mujoco_only": run_mujoco_only, "controlled": run_controlled}
    samples = {k: [] for k in loops}
    for fn in loops.values():
        fn(min(arm_steps, 5000))
    for _ in range(rounds):
        for k, fn in loops.items():
            if k == "native":
                samples[k].append(_time_block(fn, arm_steps))
            else:
                n = k if isinstance(k, int) else big
                samples[k].append(fn(arm_steps) / (max(1, arm_steps // n) * n) * 1e6)
    for sim in (*batches.values(), ctrl_sim):
        if sim.diverged.any():
            raise RuntimeError(f"bench: {int(sim.diverged.sum())} of {sim.n} batched arms diverged")
    nat = statistics.median(samples["native"])

    def entry(key) -> dict:
        us = statistics.median(samples[key])
        return {"per_arm_us": round(us, 3), "ratio": round(us / nat, 3)}

    return {
        "native_us": round(nat, 3),
        "batch": {str(n): entry(n) for n in sizes},
        "largest": big,
        "mujoco_only": entry("mujoco_only"),
        "controlled": {"controller": controller, **entry("controlled")},
        "rounds": rounds,
    }


def format_batch(result: dict) -> str:
    big = result["largest"]
    lines = [f"native MuJoCo <muscle> step (one arm): {result['native_us']:8.2f} us/step"]
    for n, r in result["batch"].items():
        lines.append(f"batch of {n:>4} arms:                 {r['per_arm_us']:8.2f} us per arm-step"
                     f"  ({r['ratio']:.2f}x native; target <= 1.5 at 256)")
    m, c = result["mujoco_only"], result["controlled"]
    lines.append(f"  of which MuJoCo alone, {big} MjData: {m['per_arm_us']:8.2f} us per arm-step  ({m['ratio']:.2f}x native)")
    lines.append(f"batch of {big:>4} arms under {c['controller']:<5}:    {c['per_arm_us']:8.2f} us per arm-step"
                 f"  ({c['ratio']:.2f}x native)")
    lines.append(f"(median of {result['rounds']} interleaved rounds)")
    return "\n".join(lines)


def run_bench(args) -> int:
    from .cli import emit_json

    if getattr(args, "clients", None):  # the lab under load: N stand-in browser tabs
        from .harness.load import format_load, run_load

        result = run_load(args.mode, args.clients, args.seconds or 20.0, engine=args.engine)
        if args.json:
            emit_json(args, result)
        else:
            print(format_load(result))
        return 0
    if getattr(args, "batch", None) is not None:
        # a batch block holds 5x --steps arm-steps: 100 000 by default, ~390 steps of 256 arms
        result = measure_batch(args.batch or [1, 16, 256], arm_steps=5 * args.steps, rounds=args.rounds)
        if args.json:
            emit_json(args, result)
        else:
            print(format_batch(result))
        return 0
    result = measure(steps=args.steps, rounds=args.rounds)
    if getattr(args, "lab", False):
        from .harness.lab_bench import lab_bench

        result["lab"] = lab_bench(seconds=args.seconds or 3.0)
    if args.json:
        emit_json(args, result)
        return 0
    print(f"per 1 ms step and per simulated second; armlab: {result['substeps']} physics step(s) of "
          f"{result['physics_dt_ms']:g} ms per 1 ms control period, native: its 1 ms timestep")
    print(f"native MuJoCo <muscle> step : {result['native_us']:8.2f} us/step  "
          f"{result['native_ms_per_sim_s']:7.2f} ms per simulated s")
    print(f"armlab step (2 Thelen + mj) : {result['armlab_us']:8.2f} us/step  "
          f"{result['armlab_ms_per_sim_s']:7.2f} ms per simulated s")
    print(f"ratio armlab/native         : {result['ratio']:8.2f}  (target <= 3)")
    for name, us in result.get("loop_us", {}).items():
        ms = result["loop_ms_per_sim_s"][name]
        print(f"full loop, {name:<17} : {us:8.2f} us/step  {ms:7.2f} ms per simulated s"
              f"  ({us / result['native_us']:.2f}x native)")
    if "lab" in result:
        from .harness.lab_bench import format_lab_bench

        print(format_lab_bench(result["lab"]))
    print(f"(median of {result['rounds']} interleaved blocks of {result['steps_per_block']} steps)")
    return 0
