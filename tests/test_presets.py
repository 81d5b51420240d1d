"""Presets: named layers over the defaults, listed by `armlab presets`, applied by --preset."""

import json

import pytest

from armlab import params as P
from armlab.cli import main
from armlab.metrics import trial_metrics
from armlab.presets import PRESETS, preset_values
from armlab.trial import run_trial

FIGURES = ("arm26", "fig6", "fig7", "fig7-model-error", "fig8", "fig9", "fig11", "fig12")


def test_one_preset_per_figure_with_a_plant():
    assert tuple(PRESETS) == FIGURES
    assert preset_values("arm26") == {}  # arm26 is the defaults


@pytest.mark.parametrize("name", FIGURES)
def test_preset_resolves_and_explains_its_changes(name):
    p = PRESETS[name]
    values = P.resolve(preset_values(name))
    for k, v in p.values.items():
        assert values[k] == v
    assert p.summary and "\n" not in p.summary
    if any(k.endswith("max_contraction_velocity") for k in p.values):
        assert "Vmax" in p.why and "damp" in p.why  # says what it changes and why


def test_preset_values_is_a_copy():
    preset_values("fig6")["payload_kg"] = 99.0
    assert PRESETS["fig6"].values["payload_kg"] != 99.0


def test_unknown_preset_is_a_one_line_param_error():
    with pytest.raises(P.ParamError) as exc:
        preset_values("fig99")
    assert "fig99" in str(exc.value) and "\n" not in str(exc.value)


def test_cli_lists_presets_one_line_each(capsys):
    assert main(["presets"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == list(FIGURES)


def test_cli_set_overrides_preset(capsys):
    rc = main(["run", "--preset", "fig6", "--set", "friction_loss=0.1", "--controller", "epc",
               "--duration", "0.05", "--json"])
    assert rc == 0
    params = json.loads(capsys.readouterr().out)["parameters"]
    assert params["friction_loss"] == 0.1
    assert params["payload_kg"] == PRESETS["fig6"].values["payload_kg"]


def test_cli_unknown_preset_exits_2(capsys):
    assert main(["run", "--preset", "fig99"]) == 2
    assert "unknown preset" in capsys.readouterr().err


def test_fig6_plant_makes_epc_oscillate_where_arm26_does_not():
    """The purpose of the less damped plant: EPC swings past the target and back."""
    def epc(name):
        return trial_metrics(run_trial(P.resolve(preset_values(name)), "epc", 5.0, record_every=5))

    arm26, fig6 = epc("arm26"), epc("fig6")
    assert arm26["oscillations"] == 0 and arm26["overshoot_pct"] == 0.0
    assert fig6["oscillations"] >= 2 and fig6["overshoot_pct"] > 10.0


def test_preset_controllers_exist():
    from armlab.controllers import CONTROLLERS

    for p in PRESETS.values():
        assert p.controller is None or p.controller in CONTROLLERS


def test_fig7_model_error_shows_epc_short_and_epc_gsc_correcting_it():
    """The preset's point, batched: EPC alone stops far outside the 5° gate; EPC+GSC (its
    controller) engages there and ends far closer, nothing diverging."""
    from armlab.batch_control import run_batch

    p = PRESETS["fig7-model-error"]
    assert p.controller == "epc-gsc" and p.values["model_error.payload_kg"] > 0
    v = [P.resolve(preset_values(p.name))]
    epc = run_batch(v, "epc", 20.0)["metrics"][0]
    gsc = run_batch(v, p.controller, 20.0)["metrics"][0]
    assert epc["steady_state_error_deg"] > 2 * P.BY_NAME["gsc.gate_deg"].default
    assert not gsc["diverged"] and abs(gsc["steady_state_error_deg"]) < 1.0
