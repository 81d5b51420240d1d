"""Named parameter sets: the physiological plant and one per paper figure that has a plant.

A preset is a layer over the defaults (``--preset NAME``, then ``--set`` on top). Where the
paper shows EPC oscillating, arm26 cannot: Thelen's force–velocity curve damps the joint so much
that EPC is overdamped (DESIGN §5). Those presets use the *less damped plant* below and say so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .params import ParamError, check_value

# The less damped plant. The force–velocity damping of a muscle scales like 1/Vmax, so Vmax
# 30 L0/s (3× arm26) cuts it threefold; 0.5 kg in the hand adds inertia, lowering the damping
# ratio further. Chosen with the converged stepping scheme (issue 10) as the mildest change of
# Vmax 10–50 L0/s × payload 0–1 kg under which EPC without friction swings past the target and
# back at least twice: 27.5 % overshoot, 2 sign changes (Vmax 25 + 1 kg and Vmax 50 + 0 kg
# also do, with more overshoot). Under the old, numerically damped step the choice was Vmax 50
# + 1 kg, which overshoots 64 % once the numerics converge.
LESS_DAMPED: dict[str, float] = {
    "flexor.max_contraction_velocity": 30.0,
    "extensor.max_contraction_velocity": 30.0,
    "payload_kg": 0.5,
}
LESS_DAMPED_WHY = (
    "arm26's Thelen force-velocity damping makes EPC overdamped, so this preset uses the less damped plant: "
    "Vmax 30 L0/s on both muscles (3x arm26, force-velocity damping ~1/Vmax) and 0.5 kg in the hand (more inertia)"
)
# FEPC's gains are not in the paper. The defaults (k_l = k_v = 1) settle fast on arm26 but on the
# less damped plant overshoot 67 % (5 sign changes), far more than EPC: the length feedback
# drives the flexor harder the longer it is. Less length and more velocity feedback damp it:
# k_l 0.5, k_v 4 settle into 2 % in 0.42 s with 1 % overshoot, the best settling time of a 4×6
# grid (k_l 0–1, k_v 0–8, measured with `armlab sweep`); the reproduction shows both.
FEPC_LESS_DAMPED: dict[str, float] = {"fepc.k_l": 0.5, "fepc.k_v": 4.0}


@dataclass(frozen=True)
class Preset:
    name: str
    summary: str  # one line for `armlab presets`
    values: dict[str, float] = field(default_factory=dict)  # overrides of the defaults
    why: str = ""  # what the preset changes and why
    controller: str | None = None  # the controller the figure shows (the lab switches to it)


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "arm26",
            "physiological plant of DESIGN §1 (the defaults): OpenSim Arm26 muscles, friction 0.1",
            {},
            "the plant armlab is built on; every other preset says how it differs from it",
        ),
        Preset(
            "fig6",
            "Fig. 6b: the less damped plant without joint friction (EPC's terminal oscillation)",
            {**LESS_DAMPED, "friction_loss": 0.0},
            LESS_DAMPED_WHY + "; friction_loss 0 as in Fig. 6b (compare with --set friction_loss=0.1)",
            controller="epc",
        ),
        Preset(
            "fig7",
            "Fig. 7: EPC alone vs EPC+GSC to 75 deg on the less damped plant",
            dict(LESS_DAMPED),
            LESS_DAMPED_WHY + "; friction 0.1 and Table 1 gains as in the paper",
            controller="epc-gsc",
        ),
        Preset(
            "fig8",
            "Fig. 8: GSC gated near steady state (gate 5 deg; ungated = --set gsc.gate_deg=130)",
            dict(LESS_DAMPED),
            LESS_DAMPED_WHY + "; gate 5 deg (the large-error band threshold)",
            controller="epc-gsc",
        ),
        Preset(
            "fig9",
            "Fig. 9: the D sweep (set gsc.*.kd to 0.0002 or 0.02) on the less damped plant",
            dict(LESS_DAMPED),
            LESS_DAMPED_WHY + "; Kd at the Table 1 value 0.0085 in every band",
            controller="epc-gsc",
        ),
        Preset(
            "fig11",
            "Fig. 11: FEPC vs EPC on the less damped plant, FEPC gains k_l 0.5, k_v 4",
            {**LESS_DAMPED, **FEPC_LESS_DAMPED},
            LESS_DAMPED_WHY + "; the paper gives no FEPC gains and the defaults (k_l 1, k_v 1) overshoot far more "
            "than EPC on this plant, so k_l 0.5, k_v 4 (best settling time of a 4x6 grid)",
            controller="fepc",
        ),
        Preset(
            "fig12",
            "Fig. 12: FEPC+GSC at once vs the two segmented schemes, plant and gains of fig11",
            {**LESS_DAMPED, **FEPC_LESS_DAMPED},
            LESS_DAMPED_WHY + "; FEPC gains as fig11; scheme thresholds at their defaults",
            controller="fepc-then-gsc",
        ),
    )
}

for _p in PRESETS.values():  # a preset naming an undeclared or out-of-range value is a bug here
    for _k, _v in _p.values.items():
        check_value(_k, _v)


def preset_values(name: str) -> dict[str, float]:
    """The overrides of preset ``name``; ParamError (one line) for an unknown name."""
    try:
        return dict(PRESETS[name].values)
    except KeyError:
        raise ParamError(f"unknown preset '{name}'; choose from {', '.join(PRESETS)}") from None


def cmd_presets(args) -> int:
    width = max(len(n) for n in PRESETS)
    for p in PRESETS.values():
        shows = f"  [{p.controller}]" if p.controller else ""
        print(f"{p.name.ljust(width)}  {p.summary}{shows}")
    return 0


def register_cli(subparsers) -> None:
    sub = subparsers.add_parser("presets", help="list the named parameter sets (one line each)")
    sub.set_defaults(func=cmd_presets)
