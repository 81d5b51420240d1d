"""The lab's Sweep tab end to end on a server: run from the panel, see the result, load a row."""

from types import SimpleNamespace

import pytest

from armlab.lab.app import LabApp
from waiting import until


@pytest.fixture
def app():
    lab = LabApp(host="127.0.0.1", port=0, controller="epc").start()
    yield lab
    lab.stop()


def _press(panel, label):
    panel._on_button(SimpleNamespace(target=SimpleNamespace(value=label), client=None))


def test_sweep_tab_runs_shows_and_loads_the_best_row(app):
    panel = app.sweep
    (name1, start1, stop1, n1), (name2, *_rest) = panel.axis_inputs
    name1.value, start1.value, stop1.value, n1.value = "antagonist_activation", 0.05, 0.3, 3
    name2.value = "(none)"
    panel.duration.value = 1.0
    panel.metric.value = "steady_state_error_deg"
    _press(panel, "Run sweep")
    assert until(lambda: not panel.runner.state().running and panel.runner.state().done == 3, 120)
    panel.sync()
    assert panel.image.visible
    ranked = panel.runner.ranked("steady_state_error_deg")
    assert panel.best.value.startswith(f"antagonist_activation={ranked[0][0]:g}")
    # loading the second-best row changes the live arm's setting through the loop
    panel.best.value = panel.best.options[1]
    panel._on_load(SimpleNamespace(client=None))
    want = ranked[1][0]
    assert until(lambda: abs(app.loop.status().values["antagonist_activation"] - want) < 1e-12, 10)


def test_sweep_tab_refuses_a_grid_that_is_too_big(app):
    panel = app.sweep
    name1, start1, stop1, n1 = panel.axis_inputs[0]
    name1.value, n1.value = "target_deg", 150
    name2, start2, stop2, n2 = panel.axis_inputs[1]
    name2.value, start2.value, stop2.value, n2.value = "antagonist_activation", 0.05, 0.3, 2
    told = []
    client = SimpleNamespace(add_notification=lambda title, body, **kw: told.append(body))
    panel._on_button(SimpleNamespace(target=SimpleNamespace(value="Run sweep"), client=client))
    assert not panel.runner.state().running and panel.runner.state().total == 0
    # refused for its size, not for a value out of range
    assert told and "300 trials is more than the lab runs" in told[0]


def test_sweep_offers_what_the_controller_uses_and_warns_about_the_rest(app):
    panel = app.sweep
    name1 = panel.axis_inputs[0][0]
    offered = set(name1.options)
    assert "gsc.kp" not in offered and not any(n.startswith(("fepc.", "gsc.", "scheme.")) for n in offered)
    assert {"friction_loss", "antagonist_activation", "model_error.strength_pct"} <= offered  # plant, EPC
    app.loop.set_controller("epc-gsc")
    app.loop.flush()
    assert until(lambda: (panel.sync() or True) and "gsc.gate_deg" in panel.axis_inputs[0][0].options, 10)
    name1.value = "gsc.gate_deg"
    app.loop.set_controller("epc")  # the gate no longer matters: still chosen, but said so
    app.loop.flush()
    assert until(lambda: (panel.sync() or True) and "no effect" in panel.warning.content, 10)
    assert "gsc.gate_deg" in panel.warning.content and name1.value == "gsc.gate_deg"
    told = []
    client = SimpleNamespace(add_notification=lambda title, body, **kw: told.append(body))
    panel.axis_inputs[0][3].value = 2
    panel._on_button(SimpleNamespace(target=SimpleNamespace(value="Run sweep"), client=client))
    assert told and "no effect on epc" in told[0]
    panel.runner.cancel()
