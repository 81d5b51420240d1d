"""Every tunable parameter, declared once.

The CLI flags (``--set NAME=VALUE``), ``armlab params``, the lab's sliders, the presets and the
parameter JSON are all derived from :data:`PARAMS`; adding a parameter is one line here.
Names follow OpenSim where it has one; units are in the name where they are not SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping


class ParamError(ValueError):
    """A parameter name or value that cannot be used; the message is one line for the user."""


@dataclass(frozen=True)
class Param:
    name: str
    unit: str  # "-" for dimensionless
    lo: float
    hi: float
    default: float
    description: str
    group: str  # which panel / controller the parameter belongs to
    step: float = 0.0  # slider resolution; 0 = derived from the range
    # a choice: the value is the index of one of these names (lo 0, hi len − 1, step 1); the
    # lab shows a dropdown, --set takes the index or the name
    choices: tuple[str, ...] = ()

    def __post_init__(self):
        if self.choices and (self.lo, self.hi, self.step) != (0.0, len(self.choices) - 1.0, 1.0):
            raise ValueError(f"{self.name}: a choice parameter runs 0..{len(self.choices) - 1} in steps of 1")

    @property
    def resolution(self) -> float:
        if self.step:
            return self.step
        span = self.hi - self.lo
        return 10 ** math.floor(math.log10(span / 1000.0)) if span > 0 else 1.0

    @property
    def range_text(self) -> str:
        if self.choices:
            return "{" + ", ".join(f"{i}={c}" for i, c in enumerate(self.choices)) + "}"
        return f"[{self.lo:g}, {self.hi:g}]"

    def choice(self, value: float) -> str:
        """The name of a choice parameter's value ('' for a numeric parameter)."""
        return self.choices[int(value)] if self.choices else ""


def choice_param(name: str, choices: tuple[str, ...], default: str, description: str, group: str) -> Param:
    """A parameter that picks one of ``choices``; its value is the index (params are floats)."""
    return Param(name, "-", 0.0, len(choices) - 1.0, float(choices.index(default)), description, group, 1.0,
                 choices)


def _muscle(prefix: str, f0: float, l0: float, ls: float, penn_deg: float, who: str) -> list[Param]:
    g = f"muscle.{prefix}"
    return [
        Param(f"{prefix}.max_isometric_force", "N", 0.0, 5000.0, f0, f"F0 of the {who}", g, 0.01),
        Param(f"{prefix}.optimal_fiber_length", "m", 0.01, 0.5, l0, f"L0, fiber length of peak active force ({who})", g, 0.0001),
        Param(f"{prefix}.tendon_slack_length", "m", 0.01, 0.5, ls, f"Ls, tendon length where it starts to bear force ({who})", g, 0.0001),
        Param(f"{prefix}.pennation_angle_deg", "deg", 0.0, 60.0, penn_deg, f"fiber pennation at optimal length ({who})", g, 0.01),
        Param(f"{prefix}.max_contraction_velocity", "L0/s", 1.0, 100.0, 10.0, f"Vmax, maximum shortening speed ({who})", g, 0.1),
        Param(f"{prefix}.tendon_strain_at_max_force", "-", 0.01, 0.2, 0.04, f"ε0T, tendon strain at F0 ({who})", g, 0.001),
    ]


def _band(band: str, kp: float, ki: float, kd: float, when: str) -> list[Param]:
    g, b = "gsc", f"gsc.{band}"
    return [
        Param(f"{b}.kp", "-", 0.0, 50.0, kp, f"proportional gain, {when} (Table 1)", g, 0.01),
        Param(f"{b}.ki", "1/s", 0.0, 50.0, ki, f"integral gain, {when} (Table 1)", g, 0.01),
        Param(f"{b}.kd", "s", 0.0, 1.0, kd, f"derivative gain, {when} (Table 1)", g, 0.0001),
    ]


GATE_MODES = ("settle", "error", "ungated")  # gsc.gate_mode: 0, 1, 2


def _controller_params() -> list[Param]:
    """The EPC family (DESIGN §3). Defaults are the paper's (Table 1) where it gives them."""
    return [
        # the EPC predictor's own plant model, made wrong on purpose
        Param("model_error.payload_kg", "kg", 0.0, 5.0, 0.0,
              "payload the plant carries on top of payload_kg that the EPC predictor does not know", "model_error", 0.01),
        Param("model_error.strength_pct", "%", -50.0, 100.0, 0.0,
              "EPC predictor's F0 of both muscles is this much above the plant's (>0: predictor thinks the arm is stronger)",
              "model_error", 0.1),
        # gain-scheduled PID (GSC), bands chosen by |e|
        Param("gsc.threshold_large_deg", "deg", 0.0, 90.0, 5.0, "|e| above this uses the large-error band", "gsc", 0.1),
        Param("gsc.threshold_small_deg", "deg", 0.0, 90.0, 1.0, "|e| at or below this uses the small-error band", "gsc", 0.01),
        *_band("large", 2.1, 1.1, 0.0085, "|e| > threshold_large_deg"),
        *_band("medium", 3.9, 0.8, 0.0085, "threshold_small_deg < |e| <= threshold_large_deg"),
        *_band("small", 4.2, 0.2, 0.0085, "|e| <= threshold_small_deg"),
        Param("gsc.global_gain", "1/unit", 0.0, 1e-5, 1.2e-7,
              "G multiplying the PID sum, activation per unit of error (Table 1's 1.2e-7 per micro-radian"
              " = 0.12 activation per rad at Kp=1)", "gsc", 1e-9),
        Param("gsc.error_units_per_rad", "1/rad", 1.0, 1e6, 1e6,
              "the unit the PID reads e in: 1e6 = micro-radian (DESIGN §3), 57.2958 = degree"
              " (Table 1 read literally: the PID then does nothing), 1 = radian", "gsc", 1.0),
        choice_param("gsc.gate_mode", GATE_MODES, "settle",
                     "when the PID (integrator included) acts: settle = from when the joint is still after"
                     " moving or |e| <= gate_deg, whichever comes first, until the target changes (DESIGN §3);"
                     " error = only while |e| <= gate_deg (the first reading); ungated = from t = 0", "gsc"),
        Param("gsc.gate_deg", "deg", 0.0, 130.0, 5.0,
              "the PID engages once |e| <= this (gate_mode error: acts only while it is); 130 = never gated"
              " (paper Fig. 8)", "gsc", 0.1),
        Param("gsc.still_deg_s", "deg/s", 0.0, 50.0, 0.5,
              "gate_mode settle: the joint counts as still below this speed, once it has moved at least this"
              " fast since the target was set (at rest before the muscles pull is not settled)", "gsc", 0.01),
        Param("gsc.still_time_s", "s", 0.0, 5.0, 0.2,
              "gate_mode settle: the PID engages once the joint was still this long", "gsc", 0.01),
        # FEPC: EPC with fiber-length and fiber-velocity feedback
        Param("fepc.k_l", "1/L0", 0.0, 10.0, 1.0, "activation per optimal-fiber-length of stretch beyond equilibrium", "fepc", 0.01),
        Param("fepc.k_v", "1/(Vmax*L0)", 0.0, 10.0, 1.0, "activation per normalized lengthening velocity", "fepc", 0.01),
        # segmented schemes (paper Fig. 12)
        Param("scheme.e_fix_deg", "deg", 0.0, 45.0, 2.0,
              "scheme 1 freezes FEPC's length at equilibrium and hands over to GSC once |e| < this"
              " (not in the paper; with 5 deg the switch comes mid-rise and a_ant 0.2 needs 32 s to come within 0.1 deg, 8 s with 2)", "scheme", 0.1),
        Param("scheme.still_deg_s", "deg/s", 0.0, 50.0, 0.5,
              "the schemes: the joint counts as still below this speed (after it first moved)", "scheme", 0.01),
        Param("scheme.still_time_s", "s", 0.0, 5.0, 0.2,
              "scheme 2 adds GSC once the joint was still this long; scheme 1 hands over then too if |e|"
              " never came below e_fix_deg", "scheme", 0.01),
    ]


PARAMS: tuple[Param, ...] = (
    # trial
    Param("target_deg", "deg", 0.0, 130.0, 75.0, "target elbow angle q* (0 = forearm hanging)", "target", 0.1),
    Param("initial_deg", "deg", 0.0, 130.0, 0.0, "elbow angle at the start of a trial", "target", 0.1),
    # plant
    Param("friction_loss", "N·m", 0.0, 5.0, 0.1, "dry friction on the elbow hinge (MuJoCo frictionloss)", "plant", 0.001),
    Param("payload_kg", "kg", 0.0, 10.0, 0.0, "mass held in the hand", "plant", 0.01),
    # activation dynamics (both muscles)
    Param("tau_act_s", "s", 0.005, 0.5, 0.05, "activation time constant (paper: 50 ms)", "activation", 0.001),
    Param("tau_deact_s", "s", 0.005, 1.0, 0.10, "deactivation time constant (paper: 100 ms)", "activation", 0.001),
    Param("antagonist_activation", "-", 0.01, 1.0, 0.10, "extensor activation a_ant held by the EPC family", "activation", 0.001),
    # muscles (OpenSim Arm26: brachialis as flexor, triceps long head as extensor)
    *_muscle("flexor", 987.26, 0.0858, 0.0535, 0.0, "flexor"),
    *_muscle("extensor", 798.52, 0.134, 0.143, math.degrees(0.2094), "extensor"),
    # controller `constant`
    Param("constant.flexor", "-", 0.0, 1.0, 0.2, "fixed flexor excitation", "constant", 0.001),
    Param("constant.extensor", "-", 0.0, 1.0, 0.1, "fixed extensor excitation", "constant", 0.001),
    *_controller_params(),
)

BY_NAME: dict[str, Param] = {p.name: p for p in PARAMS}
assert len(BY_NAME) == len(PARAMS), "duplicate parameter name"


def defaults() -> dict[str, float]:
    return {p.name: p.default for p in PARAMS}


def check_value(name: str, value: object) -> float:
    """The value as float if ``name`` is declared and ``value`` is a finite number in range."""
    p = BY_NAME.get(name)
    if p is None:
        raise ParamError(f"unknown parameter '{name}' (see `armlab params`)")
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ParamError(f"{name}: expected a number in {p.range_text} {p.unit}, got {type(value).__name__}")
    if p.choices and isinstance(value, str) and not _is_number(value):
        if value.strip() in p.choices:
            return float(p.choices.index(value.strip()))
        raise ParamError(f"{name}: '{value}' is not one of {p.range_text}")
    try:
        v = float(value)
    except ValueError:
        raise ParamError(f"{name}: '{value}' is not a number; allowed {p.range_text} {p.unit}") from None
    if not math.isfinite(v) or not (p.lo <= v <= p.hi):
        raise ParamError(f"{name}={value} is outside the allowed range {p.range_text} {p.unit}")
    if p.choices and v != int(v):
        raise ParamError(f"{name}={value} is not one of {p.range_text}")
    return v


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def parse_assignment(text: str) -> tuple[str, float]:
    """'NAME=VALUE' → (name, value), validated."""
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or not name or not value.strip():
        raise ParamError(f"malformed --set '{text}': expected NAME=VALUE, e.g. target_deg=60")
    return name, check_value(name, value.strip())


def resolve(*layers: Mapping[str, object]) -> dict[str, float]:
    """Defaults overlaid by each mapping in turn (e.g. preset, then --set), all validated."""
    values = defaults()
    for layer in layers:
        for name, value in layer.items():
            values[name] = check_value(name, value)
    return values


def in_groups(groups: Iterable[str]) -> list[Param]:
    wanted = set(groups)
    return [p for p in PARAMS if p.group in wanted]


def table() -> str:
    """All parameters as an aligned text table for ``armlab params``."""
    rows = [("name", "unit", "default", "range", "description")]
    rows += [(p.name, p.unit, f"{p.default:g}" + (f" ({p.choice(p.default)})" if p.choices else ""),
              p.range_text, p.description) for p in PARAMS]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4] for r in rows
    )
