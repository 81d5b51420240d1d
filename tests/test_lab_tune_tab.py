"""The lab's Tune tab: its runner (best so far while it runs, cancel), the panel end to end on a
server (run, Apply: the live arm's gains change, before/after kept), and the same from a real
Chromium (in the browser fixture of test_lab_browser: mandatory under CI)."""

import time
from types import SimpleNamespace

import pytest

from armlab import params as P
from armlab.lab.app import LabApp
from armlab.lab.tune_runner import BackgroundTune, showcase_scenario
from armlab.lab.tune_tab import NONE, default_range, parse_values
from armlab.sweep import Axis
from armlab.tune import OBJECTIVES, Bound, TuneProblem, gains
from test_lab_browser import _open, browser  # noqa: F401  (the Chromium fixture)
from waiting import until


def _problem(duration_s=5.0) -> TuneProblem:
    return TuneProblem("fepc", (Bound("fepc.k_l", 0.0, 4.0), Bound("fepc.k_v", 0.0, 3.0)), P.resolve({}),
                       (Axis("target_deg", (40.0, 75.0, 110.0)),), duration_s, OBJECTIVES["worst-itae"])


def test_runner_reports_the_best_while_running_and_cancel_keeps_it():
    runner = BackgroundTune()
    try:
        planned = runner.start(_problem(), 300, seed=1)
        # the best so far is there while the tune still runs (after its first generation)
        seen = until(lambda: (lambda s: s.running and s.best is not None and s)(runner.state()), 120)
        assert seen, runner.state()
        assert 0 < seen.done < planned and seen.best.score.objective > 0
        with pytest.raises(P.ParamError, match="already running"):
            runner.start(_problem(), 20)
        runner.cancel()
        assert until(lambda: not runner.state().running, 30), "cancel did not stop the tune"
        s = runner.state()
        assert s.stopped == "cancelled" and s.result is not None and not s.error
        assert s.done == len(s.result.history) < planned
        assert s.best.score.score == min(r.score.score for r in s.result.history)
        assert s.best.score.score <= s.result.start.score.score  # the start was the first candidate
    finally:
        runner.close()


def test_runner_refuses_what_the_lab_does_not_run():
    runner = BackgroundTune()
    with pytest.raises(P.ParamError, match="more than the lab runs"):
        runner.start(_problem(), 5000)
    with pytest.raises(P.ParamError, match="outside"):
        runner.start(_problem(duration_s=60.0), 20)
    with pytest.raises(P.ParamError, match="no tune result yet"):
        runner.apply(None, None)
    assert not runner.state().running


def test_gains_are_the_controllers_own():
    assert gains("epc") == ()  # EPC's groups are the plant's and the model error it is not told of
    assert set(gains("fepc")) == {"fepc.k_l", "fepc.k_v"}
    gsc = gains("epc-gsc")
    assert {"gsc.gate_deg", "gsc.large.kp"} <= set(gsc)
    assert "gsc.gate_mode" not in gsc  # a choice, not a range
    assert not any(n.startswith(("model_error.", "muscle.", "fepc.")) or n in ("friction_loss", "target_deg")
                   for n in gsc)


def test_ranges_and_scenario_values_are_checked():
    lo, hi = default_range("fepc.k_l", 1.0)
    assert lo == P.BY_NAME["fepc.k_l"].lo and lo < 1.0 < hi <= P.BY_NAME["fepc.k_l"].hi
    assert parse_values("target_deg", "Targets", "") is None
    assert parse_values("target_deg", "Targets", "40, 110").values == (40.0, 110.0)
    for bad, says in (("40,,75", "empty value"), ("40,200", "outside the allowed range"), ("40,40", "twice")):
        with pytest.raises(P.ParamError, match=says):
            parse_values("target_deg", "Targets", bad)


@pytest.fixture
def app():
    lab = LabApp(host="127.0.0.1", port=0, controller="fepc").start()
    yield lab
    lab.stop()


def _press(panel, label, told=None):
    client = SimpleNamespace(add_notification=lambda title, body, **kw: told.append(body)) if told is not None else None
    panel._on_button(SimpleNamespace(target=SimpleNamespace(value=label), client=client))


def test_tune_tab_runs_applies_and_keeps_before_and_after(app):
    panel, loop, shelf = app.shared.tune, app.loop, app.shared.runs
    (n1, _, _), (n2, _, _), (n3, _, _) = panel.gain_inputs
    assert (n1.value, n2.value, n3.value) == ("fepc.k_l", "fepc.k_v", NONE)
    assert set(n1.options) == {NONE, "fepc.k_l", "fepc.k_v"}
    panel.duration.value, panel.budget.value = 1.0, 20
    _press(panel, "Run tune")
    assert until(lambda: not panel.runner.state().running, 180)
    panel.sync()
    s = panel.runner.state()
    assert s.stopped == "budget" and s.done == s.planned <= 20, panel.status.content
    assert panel.progress.value == 100.0 and "best so far" in panel.best_md.content
    assert f"{s.best.score.objective:.4g}" in panel.best_md.content
    panel._on_apply(SimpleNamespace(client=None))
    assert until(lambda: not panel.runner.state().applying, 120)
    names = [r.name for r in shelf.runs()]
    assert len(names) == 2 and names[0].startswith("before tune") and names[1].startswith("after tune"), names
    worst = showcase_scenario(s.result)
    before, after = shelf.runs()
    assert before.values["target_deg"] == after.values["target_deg"] == worst["target_deg"]
    assert all(after.values[k] == v for k, v in s.best.values.items())
    assert all(before.values[k] == s.problem.base[k] for k in s.best.values)
    loop.flush()
    live = loop.status().values
    assert all(live[k] == v for k, v in s.best.values.items())  # the live arm took the gains
    assert live["target_deg"] == s.problem.base["target_deg"]  # and kept its own target


def test_tune_tab_says_why_it_does_not_start(app):
    panel = app.shared.tune
    told = []
    for name, *_ in panel.gain_inputs:
        name.value = NONE
    _press(panel, "Run tune", told)
    assert told and "choose at least one gain" in told[-1]
    panel.gain_inputs[0][0].value = "fepc.k_l"
    panel.scenario_inputs[0][2].value = "40,500"
    _press(panel, "Run tune", told)
    assert "outside the allowed range" in told[-1]
    assert not panel.runner.state().running
    app.loop.set_controller("epc")
    app.loop.flush()
    assert until(lambda: (panel.sync() or True) and "no gains to tune" in panel.for_md.content, 10)
    assert panel.gain_inputs[0][0].options == (NONE,)


def test_tune_tab_in_the_browser(browser, app):  # noqa: F811
    """Pick the gains in the Tune tab, run a small tune, see progress and the best value, Apply:
    the live arm takes the gains and the before/after runs are kept."""
    panel, loop, shelf = app.shared.tune, app.loop, app.shared.runs
    page = _open(browser, app.url)
    page.get_by_role("tab", name="Tune").click()
    # the left panel (its tab strip and the Tune tab's controls), not the Run tab's "Trial length"
    tab = page.locator("div").filter(has=page.get_by_role("tab", name="Tune")).filter(
        has=page.get_by_role("button", name="Run tune")).last
    names = tab.get_by_role("combobox", name="Name")
    names.nth(1).click()
    page.get_by_role("option", name=NONE, exact=True).click()  # tune k_l alone
    assert until(lambda: panel.gain_inputs[1][0].value == NONE, 10)
    for label, value in (("Trial length (s)", "1"), ("Budget (trials)", "12")):
        box = tab.get_by_label(label)
        box.fill(value)
        box.press("Enter")
    assert until(lambda: panel.duration.value == 1.0 and panel.budget.value == 12, 10)
    t0 = time.monotonic()
    tab.get_by_role("button", name="Run tune").click()
    tab.get_by_text("trials in").first.wait_for(timeout=180_000)  # finished: "12/12 trials in …"
    wall = time.monotonic() - t0
    s = panel.runner.state()
    assert s.stopped == "budget" and list(s.best.values) == ["fepc.k_l"]
    tab.get_by_text("best so far").first.wait_for(timeout=10_000)
    tab.get_by_text(f"best {s.best.score.objective:.4g}").first.wait_for(timeout=10_000)
    print(f"\nthe tab's tune of {s.done} trials took {wall:.1f} s wall ({s.wall_s:.1f} s searching)")
    tab.get_by_role("button", name="Apply to the live arm").click()
    assert until(lambda: len(shelf.runs()) == 2 and not panel.runner.state().applying, 120), shelf.runs()
    assert until(lambda: loop.status().values["fepc.k_l"] == s.best.values["fepc.k_l"], 10)
    tab.get_by_text("kept before tune").first.wait_for(timeout=10_000)
    def legends():
        return " | ".join(page.locator(".u-legend").all_inner_texts())

    assert until(lambda: "before tune" in legends() and "after tune" in legends(), 20), legends()
    page.close()
