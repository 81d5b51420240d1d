"""Present mode and the shared arm's room (issue 13 item 1), in real Chromium pages.

The presenter's page (opened with the token) steers and both pages see the same arm; a viewer's
controls are disabled and its change attempts — even from a page whose script was altered to
unlock them — never reach the simulation; a wrong token is a viewer; the hand-over lets viewers
steer and the hand-back stops them. Shared mode tells the other pages who changed what and has
a Reset to defaults for the room. Everything on 127.0.0.1.
"""

from __future__ import annotations

import re
import time

import pytest
from test_lab_browser import FOREARM, _pose, browser  # noqa: F401  (browser: the Chromium fixture)
from waiting import until

TARGET = "Target angle (deg)"
# Every notification's text a page showed, kept from its first moment: on a loaded machine
# Playwright may look only after a short notice has closed.
HEARD = """window.__heard = [];
new MutationObserver(() => document.querySelectorAll('.mantine-Notifications-notification,.mantine-Notification-root')
  .forEach((n) => { if (!window.__heard.includes(n.textContent)) window.__heard.push(n.textContent); }))
  .observe(document, {childList: true, subtree: true, characterData: true});"""


@pytest.fixture
def pages(browser):  # noqa: F811
    """Opens lab pages; closes them after the test, passed or not (an open page costs CPU)."""
    opened = []

    def open_page(url):
        page = browser.new_page(viewport={"width": 1600, "height": 950})
        opened.append(page)
        page.add_init_script(HEARD)
        page.goto(url)
        page.get_by_text("Try this first").first.wait_for(timeout=60_000)
        return page

    yield open_page
    for page in opened:
        page.close()


def _roles(app) -> list:
    return sorted(str(app.room.role(cid)) for cid in app.server.get_clients())


def _slider_value(page, label: str = TARGET) -> float:
    return float(page.get_by_role("slider", name=label).get_attribute("aria-valuenow"))


def _press(page, key: str, label: str = TARGET) -> None:
    slider = page.get_by_role("slider", name=label)
    slider.focus()
    slider.press(key)


def _unlock_page(page) -> None:
    """What a tampering viewer could do: tell the page script it may steer (the server has not)."""
    page.evaluate("() => document.querySelectorAll('[data-armlab-role]')"
                  ".forEach((e) => e.setAttribute('data-armlab-role', 'steer'))")
    until(lambda: not page.get_by_role("slider", name=TARGET).is_disabled(), 10)


def _heard(page, text: str, timeout: float = 20.0) -> bool:
    """Whether the page showed a notification containing ``text`` (see :data:`HEARD`)."""
    return until(lambda: any(text in t for t in page.evaluate("() => window.__heard || []")), timeout)


def _settled(app, seconds: float = 1.0):
    """The simulation's values after every message sent so far had time to arrive."""
    time.sleep(seconds)
    app.loop.flush()
    return app.loop.status().values


@pytest.fixture
def present():
    from armlab.lab.app import LabApp

    app = LabApp(port=0, controller="epc", mode="present").start()
    yield app
    app.stop()


def test_serve_present_prints_the_viewers_and_the_presenters_url(monkeypatch, capsys):
    from armlab.cli import main
    from armlab.lab import cli as lab_cli

    served = []
    monkeypatch.setattr(lab_cli, "serve_until_stopped", lambda app: (served.append(app.token), app.stop()))
    assert main(["serve", "--mode", "present", "--port", "0"]) == 0
    assert main(["serve", "--mode", "present", "--port", "0"]) == 0
    out = capsys.readouterr().out.splitlines()
    lines = [line for line in out if line.startswith("armlab lab:")]
    assert len(lines) == 4, out
    viewers, presenter = lines[:2]
    token = served[0]
    assert re.search(r"http://127\.0\.0\.1:\d+(\s|$)", viewers) and token not in viewers
    assert "presenter" in presenter
    assert re.search(rf"http://127\.0\.0\.1:\d+/\?presenter={re.escape(token)}(\s|$)", presenter), presenter
    assert len(token) >= 16 and served[1] != token  # random, not a fixed word


def test_a_change_is_announced_by_its_name_value_and_unit():
    from armlab.lab.gui import change_text

    assert change_text("target_deg", 60.0) == "Someone set Target angle to 60°"
    assert change_text("payload_kg", 0.25) == "Someone set Payload to 0.25 kg"
    assert change_text("gsc.gate_mode", 1.0) == "Someone set Gate mode to error"


def test_the_presenter_steers_a_viewer_only_watches(pages, present):
    app = present
    presenter = pages(app.presenter_url)
    viewer = pages(app.url)
    wrong = pages(app.url + "/?presenter=not-the-token")
    assert until(lambda: _roles(app) == ["presenter", "viewer", "viewer"], 30), _roles(app)
    presenter.get_by_text("You are presenting").first.wait_for(timeout=10_000)
    for page in (viewer, wrong):
        page.get_by_text("Watching the presenter").first.wait_for(timeout=10_000)
    assert _heard(wrong, "Not the presenter's link")
    assert "presenter=" not in presenter.url  # off the address bar a projector shows

    # a viewer's controls are disabled on its page; the presenter's are not
    for page in (viewer, wrong):
        assert until(lambda p=page: p.get_by_role("slider", name=TARGET).is_disabled(), 10)
        assert page.get_by_role("button", name="Pause").is_disabled()
        assert page.get_by_role("button", name="Reset to defaults").is_disabled()
    assert not presenter.get_by_role("slider", name=TARGET).is_disabled()
    assert presenter.get_by_role("button", name="Let everyone steer").is_visible()
    assert viewer.get_by_role("button", name="Let everyone steer").count() == 0

    # a viewer's attempt changes nothing: the keys go nowhere on its page ...
    before = app.loop.status().values["target_deg"]
    _press(viewer, "Home")
    assert _settled(app)["target_deg"] == before and _slider_value(viewer) == before
    # ... and from a page altered to send them anyway, the server drops them
    _unlock_page(wrong)
    _press(wrong, "Home")
    assert until(lambda: _slider_value(wrong) == 0.0, 10), "the altered page did not even try"
    assert _settled(app)["target_deg"] == before
    assert app.controls.params["target_deg"].value == before and _slider_value(presenter) == before
    wrong.get_by_role("button", name="Pause").click()
    wrong.get_by_role("button", name="Reset to defaults").click()
    time.sleep(1.0)
    assert app.loop.status().playing

    # what a viewer may do: take the run and its setting home (the downloads change nothing)
    viewer.get_by_role("tab", name="Presets").click()  # tabs are the page's own, open to all
    for name in ("Download run (CSV)", "Download parameters (JSON)"):
        assert not viewer.get_by_role("button", name=name).is_disabled(), name
    with viewer.expect_download(timeout=20_000) as dl:
        viewer.get_by_role("button", name="Download run (CSV)").click()
    assert dl.value.suggested_filename.startswith("armlab-epc-")
    assert open(dl.value.path()).read().startswith("# armlab run")
    assert app.loop.status().playing and _settled(app)["target_deg"] == before
    viewer.get_by_role("tab", name="Run").click()

    # the presenter steers: the arm follows, and every page shows it
    _press(presenter, "Home")
    _press(presenter, "ArrowRight")
    assert app.loop.wait_for(lambda s: s.target_deg == pytest.approx(0.1), 10), app.loop.status().target_deg
    assert until(lambda: _slider_value(viewer) == pytest.approx(0.1), 10)
    app.loop.set_speed(4.0)
    assert app.loop.wait_for(lambda s: s.snapshot.angle_deg < 40.0, 30)
    presenter.get_by_role("button", name="Pause").click()
    assert app.loop.wait_for(lambda s: not s.playing, 10)
    # paused: both pages come to rest on the same forearm pose
    assert until(lambda: _pose(presenter, FOREARM) is not None and _pose(viewer, FOREARM) is not None)
    assert until(lambda: max(abs(a - b) for a, b in zip(_pose(presenter, FOREARM), _pose(viewer, FOREARM))) < 1e-3,
                 10), (_pose(presenter, FOREARM), _pose(viewer, FOREARM))


def test_the_hand_over_lets_viewers_steer_and_the_hand_back_stops_them(pages, present):
    app = present
    presenter = pages(app.presenter_url)
    viewer = pages(app.url)
    assert until(lambda: _roles(app) == ["presenter", "viewer"], 30), _roles(app)
    presenter.get_by_text("You are presenting").first.wait_for(timeout=10_000)
    assert until(lambda: viewer.get_by_role("slider", name=TARGET).is_disabled(), 10)

    presenter.get_by_role("button", name="Let everyone steer").click()
    viewer.get_by_text("The presenter handed over").first.wait_for(timeout=10_000)
    assert until(lambda: not viewer.get_by_role("slider", name=TARGET).is_disabled(), 10)
    _press(viewer, "Home")
    assert app.loop.wait_for(lambda s: s.target_deg == 0.0, 10), app.loop.status().target_deg
    # the presenter hears who changed what (after a hand-over the room is as shared mode)
    assert _heard(presenter, "Someone set Target angle to 0°")

    presenter.get_by_role("button", name="Take back control").click()
    viewer.get_by_text("Watching the presenter").first.wait_for(timeout=10_000)
    assert until(lambda: viewer.get_by_role("slider", name=TARGET).is_disabled(), 10)
    _unlock_page(viewer)
    _press(viewer, "End")
    assert until(lambda: _slider_value(viewer) == 130.0, 10), "the altered page did not even try"
    assert _settled(app)["target_deg"] == 0.0


def test_shared_mode_tells_the_others_and_resets_to_defaults(pages):
    from armlab.lab.app import LabApp

    app = LabApp(port=0, controller="epc", mode="shared").start()
    try:
        first, second = pages(app.url), pages(app.url)
        assert until(lambda: len(app.server.get_clients()) == 2, 30)
        start = dict(app.loop.status().values)
        assert start["target_deg"] != 0.0
        _press(first, "Home")
        assert app.loop.wait_for(lambda s: s.target_deg == 0.0, 10)
        assert _heard(second, "Someone set Target angle to 0°")
        first.get_by_role("tab", name="Controller").click()
        first.get_by_role("combobox", name="Controller").click()
        first.get_by_role("option", name="fepc", exact=True).click()
        assert app.loop.wait_for(lambda s: s.controller == "fepc", 10)
        first.get_by_role("tab", name="Run").click()
        assert _heard(second, "Someone chose the fepc controller")
        assert not _heard(first, "Someone set Target angle", 1.0)  # not told of its own change

        second.get_by_role("button", name="Reset to defaults").click()
        assert app.loop.wait_for(lambda s: s.values == start and s.controller == "epc", 10), \
            (app.loop.status().controller, app.loop.status().target_deg)
        assert until(lambda: _slider_value(first) == start["target_deg"], 10)
        assert _heard(first, "Someone reset the lab to its starting values")
    finally:
        app.stop()
