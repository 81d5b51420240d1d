"""The lab in a real browser: Debian's Chromium driven by Playwright.

Checks that the page loads with its controls, that moving the target slider from the keyboard
reaches the simulation, moves the arm in the browser's scene and changes the angle plot's
data there; and the lab as its users meet it (issue 12): the arm moves without a click, a bad
typed value reverts and says the range, a stopped server is announced, two kept runs appear by
name in the legends and the metrics table, a lesson runs from its button, a drag moves the arm,
small screens keep the arm and reach the plots. Saves the comparison and walk-through views
(static/comparison.png, static/walkthrough.png when ARMLAB_SCREENSHOT is set).
Skips without Chromium or Playwright, except under CI, where that is a failure.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from waiting import until as _until

CHROMIUM = os.environ.get("ARMLAB_CHROMIUM", "/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
REPO = Path(__file__).resolve().parents[1]
FOREARM = "/arm/body_forearm"


def _need(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (required when CI is set)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _need("playwright is not installed (pip install playwright)")
    if not (Path(CHROMIUM).exists() or shutil.which(CHROMIUM)):
        _need(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


@pytest.fixture
def lab():
    from armlab.lab.app import LabApp

    app = LabApp(port=0, controller="epc").start()
    yield app
    app.stop()


def _pose(page, node: str):
    """The orientation (wxyz) the browser holds for a scene node, or None if it has none yet.

    viser 1.1.1 keeps node poses out of the scene-tree store (no re-render per frame), in
    ``__viserMutable.nodePoseData``; the scene tree only proves the node exists.
    """
    return page.evaluate(
        "(n) => { if (!(n in window.__viserSceneTree.getState())) return null;"
        " const p = (window.__viserMutable.nodePoseData || {})[n];"
        " return p && p.wxyz ? Array.from(p.wxyz) : null; }", node)


def _plot_target_last(page, uuid: str, series: int):
    return page.evaluate("([u, i]) => { const p = (window.__viserTestpoints.uplots || {})[u];"
                         " if (!p) return null; const d = p.chart.data[i];"
                         " return d && d.length ? d[d.length - 1] : null; }", [uuid, series])


def test_target_slider_moves_arm_and_plot(browser, lab, tmp_path):
    page = browser.new_page(viewport={"width": 1600, "height": 950})
    page.goto(lab.url)
    # the controls appear
    page.get_by_text("Target angle (deg)").first.wait_for(timeout=30_000)
    page.get_by_role("button", name="Pause").wait_for(timeout=10_000)  # the first visitor starts the arm
    for tab in ("Run", "Controller", "Arm", "Presets", "Help"):
        page.get_by_role("tab", name=tab).wait_for(timeout=10_000)
    for text in ("Run trial", "Speed (× real time)", "Elbow angle (deg)", "Tendon force (N)"):
        page.get_by_text(text, exact=True).first.wait_for(timeout=10_000)
    assert _until(lambda: _pose(page, FOREARM) is not None), "the arm is not in the browser's scene"

    lab.loop.play()
    lab.loop.set_speed(4.0)
    assert lab.loop.wait_for(lambda s: abs(s.snapshot.angle_deg - 75.0) < 10.0, 30)

    angle_uuid = lab.plots.handles["angle"]._impl.uuid
    labels = [s.get("label") for s in lab.plots.handles["angle"].series]
    target_series = labels.index("target")
    assert _until(lambda: _plot_target_last(page, angle_uuid, target_series) == pytest.approx(75.0))
    pose_before = _pose(page, FOREARM)

    # keyboard on the focused slider, as a user would: Home takes it to its minimum
    slider = page.locator("xpath=//*[text()='Target angle (deg)']/ancestor::*"
                          "[.//*[@role='slider']][1]//*[@role='slider']").first
    slider.focus()
    slider.press("Home")
    slider.press("ArrowRight")
    assert lab.loop.wait_for(lambda s: s.target_deg == pytest.approx(0.1), 10), lab.loop.status().target_deg
    assert lab.controls.params["target_deg"].value == pytest.approx(0.1)

    # the browser's plot shows the new target; its arm moved
    assert _until(lambda: _plot_target_last(page, angle_uuid, target_series) == pytest.approx(0.1))
    assert lab.loop.wait_for(lambda s: s.snapshot.angle_deg < 40.0, 30)
    assert _until(lambda: max(abs(a - b) for a, b in zip(_pose(page, FOREARM), pose_before)) > 0.05), \
        "the forearm's pose did not change in the browser"

    page.close()


def test_presets_files_and_refusals_in_the_browser(browser, lab, tmp_path):
    """The Presets tab from the browser: pick a preset, download the run, upload a bad file."""
    import csv
    import json

    page = browser.new_page(viewport={"width": 1600, "height": 950})
    page.goto(lab.url)
    page.get_by_text("Target angle (deg)").first.wait_for(timeout=30_000)
    page.get_by_role("tab", name="Presets").click()

    try:
        from armlab.presets import PRESETS
    except ImportError:
        PRESETS = {}
    if PRESETS:
        name = list(PRESETS)[-1]
        page.get_by_role("combobox", name="Preset").click()
        page.get_by_role("option", name=name, exact=True).click()
        expected = {**lab.loop.status().values, **PRESETS[name].values}
        assert lab.loop.wait_for(lambda s: all(s.values[k] == v for k, v in PRESETS[name].values.items()), 10)
        assert _until(lambda: all(lab.controls.params[k].value == expected[k] for k in PRESETS[name].values))
        assert lab.controls.preset.value == name
        lab.loop.set_param("initial_deg", 5.0)  # one value changed: no longer the preset's setting
        combo = page.get_by_role("combobox", name="Preset")
        assert _until(lambda: combo.input_value() == f"custom (from {name})"), combo.input_value()

    lab.loop.run_trial(1.0)
    assert lab.loop.wait_for(lambda s: s.whole_run, 30)
    with page.expect_download(timeout=20_000) as dl:
        page.get_by_text("Download run (CSV)").click()
    path = tmp_path / "run.csv"
    dl.value.save_as(path)
    assert dl.value.suggested_filename.startswith(f"armlab-{lab.loop.status().controller}-")
    lines = path.read_text().splitlines()
    comments = [line for line in lines if line.startswith("#")]
    assert lines[: len(comments)] == comments  # the file says what it is before the table
    assert any(line.startswith("# param target_deg = ") for line in comments)
    assert any(line.startswith("# metric settling_time_s = ") for line in comments)
    rows = list(csv.reader(lines[len(comments):]))
    columns, data = lab.loop.run_table()
    assert rows[0] == columns and len(rows) == len(data) + 1

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"target_deg": 500, "bogus": 1}))
    before = dict(lab.loop.status().values)
    with page.expect_file_chooser(timeout=10_000) as chooser:
        page.get_by_text("Upload parameters (JSON)").click()
    chooser.value.set_files(str(bad))
    page.get_by_text("bad.json refused").first.wait_for(timeout=10_000)
    message = page.get_by_text("bogus").first.inner_text()
    assert "target_deg" in message and "bogus" in message
    lab.loop.flush()
    assert lab.loop.status().values == before  # the current setting is kept

    # round trip: download the parameters, change one, upload them back
    with page.expect_download(timeout=20_000) as dl:
        page.get_by_text("Download parameters (JSON)").click()
    doc = json.loads(open(dl.value.path()).read())
    assert doc["values"] == before and doc["controller"] == lab.loop.status().controller
    doc["values"]["target_deg"] = 50.0
    good = tmp_path / "good.json"
    good.write_text(json.dumps(doc))
    with page.expect_file_chooser(timeout=10_000) as chooser:
        page.get_by_text("Upload parameters (JSON)").click()
    chooser.value.set_files(str(good))
    assert lab.loop.wait_for(lambda s: s.values["target_deg"] == 50.0, 10)
    assert _until(lambda: lab.controls.params["target_deg"].value == 50.0)
    page.close()


def test_sandbox_gives_each_browser_tab_its_own_arm(browser):
    """Two real tabs on a sandbox server: each has the whole page and its own running arm; Pause
    in one pauses only its arm; a third tab past --max-sessions reads that the lab is full."""
    from armlab.lab.app import LabApp

    app = LabApp(port=0, controller="epc", mode="sandbox", max_sessions=2).start()
    pages = []
    try:
        for _ in range(2):
            page = browser.new_page(viewport={"width": 1600, "height": 950})
            page.goto(app.url)
            page.get_by_role("button", name="Pause").wait_for(timeout=30_000)
            page.get_by_text("Elbow angle (deg)", exact=True).first.wait_for(timeout=10_000)
            pages.append(page)
        assert _until(lambda: len(app.sessions()) == 2)
        assert all(_until(lambda p=p: _pose(p, FOREARM) is not None) for p in pages)
        pages[0].get_by_role("button", name="Pause").click()
        first, second = (app.sessions()[k] for k in sorted(app.sessions()))
        assert first.loop.wait_for(lambda s: not s.playing, 20)
        t = second.loop.status().snapshot.time
        assert second.loop.wait_for(lambda s: s.playing and s.snapshot.time > t + 0.3, 20)
        pages[0].get_by_role("button", name="Play").wait_for(timeout=10_000)  # its own label changed
        assert pages[1].get_by_role("button", name="Pause").is_visible()

        full = browser.new_page()
        full.goto(app.url)
        full.get_by_text("The lab is full (2 sessions).").wait_for(timeout=30_000)
        pages.append(full)
        pages.pop(0).close()  # a closed tab frees its session
        assert _until(lambda: len(app.sessions()) == 1)
        # the session leaves the table before its close() has stopped the loop
        assert _until(lambda: not first.loop.alive) and second.loop.alive
    finally:
        for p in pages:
            p.close()
        app.stop()


# --- the lab as its users meet it (issue 12) ------------------------------------------------------

def _open(browser, url, viewport=(1600, 950)):
    page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    page.goto(url)
    page.get_by_text("Try this first").first.wait_for(timeout=30_000)
    return page


def test_the_arm_moves_without_a_click(browser):
    """A page opens on a running arm (sandbox: its own), its plot drawn from the first frame;
    --paused (autoplay=False) keeps the arm waiting for Play."""
    from armlab.lab.app import LabApp

    app = LabApp(port=0, controller="epc", mode="sandbox").start()
    paused = LabApp(port=0, controller="epc", mode="sandbox", autoplay=False).start()
    try:
        still = _open(browser, paused.url)  # its forearm stays at the initial angle
        assert _until(lambda: _pose(still, FOREARM) is not None)
        (quiet,) = paused.sessions().values()
        still.get_by_role("button", name="Play").wait_for(timeout=10_000)
        start_pose = _pose(still, FOREARM)

        page = _open(browser, app.url)
        (session,) = app.sessions().values()
        assert _until(lambda: _pose(page, FOREARM) is not None)
        assert _until(lambda: max(abs(a - b) for a, b in zip(_pose(page, FOREARM), start_pose)) > 0.05, 20), \
            "the forearm did not move on its own"
        assert session.loop.status().playing
        page.get_by_role("button", name="Pause").wait_for(timeout=10_000)
        # the angle plot shows the run from its start (x from t = 0, not an empty 0-100 axis)
        uuid = session.plots.handles["angle"]._impl.uuid
        assert _until(lambda: page.evaluate(
            "(u) => { const p = (window.__viserTestpoints.uplots || {})[u];"
            " return p ? p.chart.data[0][0] : null; }", uuid) == pytest.approx(0.0))
        assert not quiet.loop.status().playing and quiet.loop.status().snapshot.time == 0.0
        page.close()
        still.close()
    finally:
        app.stop()
        paused.stop()


def test_a_bad_typed_value_reverts_and_says_the_range(browser, lab):
    """Typed keystrokes wait for Enter; an out-of-range or non-numeric entry is not applied,
    the box goes back and the page says the allowed range."""
    page = _open(browser, lab.url)
    box = page.get_by_label("Target angle (deg) value")
    box.wait_for(timeout=10_000)
    before = lab.loop.status().values["target_deg"]
    box.focus()
    box.fill("")
    box.press_sequentially("4")  # an intermediate keystroke: 4 is in range but not meant
    time.sleep(0.6)
    lab.loop.flush()
    assert lab.loop.status().values["target_deg"] == before
    box.press_sequentially("0")
    box.press("Enter")
    assert lab.loop.wait_for(lambda s: s.values["target_deg"] == 40.0, 10)

    box.fill("")
    box.press_sequentially("500")
    box.press("Enter")
    page.get_by_text("outside the allowed range [0, 130]").first.wait_for(timeout=10_000)
    assert _until(lambda: box.input_value() == "40")
    lab.loop.flush()
    assert lab.loop.status().values["target_deg"] == 40.0

    box.focus()
    box.fill("")
    box.press_sequentially("abc")
    page.get_by_role("button", name="Reset", exact=True).click()  # leaving the box commits it
    notice = page.locator("#armlab-notice")
    notice.wait_for(timeout=10_000)
    assert "not a number" in notice.inner_text() and "0 to 130" in notice.inner_text()
    assert _until(lambda: box.input_value() == "40")
    assert lab.loop.status().values["target_deg"] == 40.0
    # the slider has its label as accessible name; PageDown moves it a tenth of the range
    slider = page.get_by_role("slider", name="Target angle (deg)")
    slider.focus()
    slider.press("PageDown")
    assert lab.loop.wait_for(lambda s: s.values["target_deg"] == pytest.approx(27.0), 10)
    page.close()


def test_a_stopped_server_is_announced(browser):
    from armlab.lab.app import LabApp

    app = LabApp(port=0, controller="epc").start()
    page = _open(browser, app.url)
    status = page.locator(".armlab-status")
    assert _until(lambda: "Running" in status.inner_text(), 20)
    app.stop()
    # The page says so 3 s after the last heartbeat (page_hook.STALE_S). Not timed here: in
    # headless software-WebGL Chromium on a loaded machine viser's page itself stalls for
    # seconds when its socket closes, with or without the lab's script.
    page.get_by_text("Disconnected from the lab server").first.wait_for(timeout=40_000)
    assert "Running" not in status.inner_text()
    page.close()


def _legend(page) -> str:
    return " | ".join(page.locator(".u-legend").all_inner_texts())


def test_two_kept_runs_appear_by_name_in_legend_and_table(browser, lab, tmp_path):
    """EPC and FEPC on fig11's plant, kept with the Keep run button: both names in every plot's
    legend and in the metrics table; a rename shows everywhere. Saves the comparison view
    (static/comparison.png when ARMLAB_SCREENSHOT is set)."""
    from armlab.presets import PRESETS

    page = _open(browser, lab.url, viewport=(1280, 800))
    loop, runs = lab.loop, lab.shared.runs
    for controller in ("epc", "fepc"):
        loop.set_params(dict(PRESETS["fig11"].values), controller=controller)
        loop.run_trial(5.0)
        assert loop.wait_for(lambda s: s.whole_run and s.controller == controller, 60)
        n = len(runs.runs())
        page.get_by_role("button", name="Keep run").click()
        assert _until(lambda: len(runs.runs()) == n + 1)
    names = [r.name for r in runs.runs()]
    assert names[0].startswith("epc · ") and names[1].startswith("fepc · fig11")
    metrics = page.locator("table").filter(has_text="settle 2 %")
    assert _until(lambda: all(n in _legend(page) for n in names), 20), _legend(page)
    assert _until(lambda: all(n in metrics.first.inner_text() for n in names), 20)
    assert page.locator(".u-legend").count() == 4 and all(
        names[0] in t for t in page.locator(".u-legend").all_inner_texts())
    # the angle plot spans the whole 5 s trial, as its data does (a rebuilt chart kept a stale range)
    def x_span():
        uuid = lab.plots.handles["angle"]._impl.uuid
        return page.evaluate("(u) => { const p = (window.__viserTestpoints.uplots || {})[u]; if (!p) return null;"
                             " const c = p.chart, x = c.data[0]; return [x[x.length - 1], c.scales.x.max]; }", uuid)
    assert _until(lambda: x_span() is not None and x_span()[0] == pytest.approx(5.0)
                  and x_span()[1] == pytest.approx(5.0), 20), x_span()
    # editable: the new name is the legend's and the table's
    box = page.get_by_label("Run 1", exact=True)
    box.fill("EPC on the less damped plant")
    assert _until(lambda: "EPC on the less damped plant" in _legend(page), 20)
    assert _until(lambda: "EPC on the less damped plant" in metrics.first.inner_text(), 20)
    # a kept run downloads with its own name and header
    with page.expect_download(timeout=20_000) as dl:
        page.get_by_role("button", name="CSV").first.click()
    assert dl.value.suggested_filename.startswith("armlab-epc-")
    text = open(dl.value.path()).read()
    assert text.startswith("# armlab run: EPC on the less damped plant\n# controller: epc")
    page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
    page.wait_for_timeout(1500)
    out = REPO / "static" / "comparison.png" if os.environ.get("ARMLAB_SCREENSHOT") else tmp_path / "cmp.png"
    page.screenshot(path=str(out))
    assert out.stat().st_size > 10_000
    # remove one: gone from the legend
    page.get_by_role("button", name="Remove").first.click()
    assert _until(lambda: "EPC on the less damped plant" not in _legend(page), 20)
    page.close()


def _screen_of(page, node: str):
    """Where the browser draws scene node ``node`` (page pixels), from its three.js object."""
    return page.evaluate(
        "(n) => { const m = window.__viserMutable, o = (m.nodeRefFromName || {})[n];"
        " if (!o || !m.camera || !m.canvas) return null; const w = new o.position.constructor();"
        " o.getWorldPosition(w); w.project(m.camera); const r = m.canvas.getBoundingClientRect();"
        " return [r.left + (w.x + 1) / 2 * r.width, r.top + (1 - w.y) / 2 * r.height]; }", node)


def test_dragging_the_forearm_pulls_the_arm(browser, lab):
    """Mouse held on the hand and moved: a spring torque pulls the arm toward the pointer (it
    shows in the CSV's applied_torque column); released, the pull stops."""
    page = _open(browser, lab.url)
    loop = lab.loop
    # still, so the hand is where the page draws it when the mouse goes down on it
    assert loop.wait_for(lambda s: s.playing and abs(s.snapshot.angle_deg - 75.0) < 10.0
                         and abs(s.snapshot.velocity) < 0.02, 60)
    hand = "/arm/body_forearm/geom_hand"
    elbow = "/arm/body_forearm/geom_pulley"
    assert _until(lambda: _screen_of(page, hand) is not None and _screen_of(page, elbow) is not None)
    (hx, hy), (ex, ey) = _screen_of(page, hand), _screen_of(page, elbow)
    held = loop.status().snapshot.angle_deg
    page.mouse.move(hx, hy)
    page.mouse.down()
    # pull the hand round the elbow (on screen), 50° in small moves
    r, phi0 = math.hypot(hx - ex, hy - ey), math.atan2(hy - ey, hx - ex)
    for k in range(1, 21):
        phi = phi0 + math.radians(50) * k / 20
        page.mouse.move(ex + r * math.cos(phi), ey + r * math.sin(phi))
        page.wait_for_timeout(50)
    try:
        assert loop.wait_for(lambda s: abs(s.snapshot.angle_deg - held) > 10.0, 20), \
            (held, loop.status().snapshot.angle_deg)
    finally:
        page.mouse.up()
    columns, rows = loop.run_table()
    torque = rows[:, columns.index("applied_torque")]
    assert np.max(np.abs(torque)) > 1.0  # the pull is in the CSV
    loop.flush()
    assert _until(lambda: loop.run_table()[1][-1, columns.index("applied_torque")] == 0.0, 10), \
        "the pull did not stop at release"
    page.close()


def test_small_screens_keep_the_arm_and_reach_the_plots(browser, lab):
    """800×600: the plots area starts collapsed and the arm is on screen; 390×844 (a phone):
    the plots and metrics open from viser's bottom sheet. Space toggles Play/Pause."""
    page = _open(browser, lab.url, viewport=(800, 600))
    canvas = "(() => { const r = window.__viserMutable.canvas.getBoundingClientRect(); return [r.left, r.right]; })()"
    assert _until(lambda: (lambda lr: lr[1] - lr[0] > 300)(page.evaluate(canvas)), 20), page.evaluate(canvas)
    left, right = page.evaluate(canvas)
    assert _until(lambda: _screen_of(page, "/arm/body_forearm/geom_hand") is not None)
    x, y = _screen_of(page, "/arm/body_forearm/geom_hand")
    assert left < x < right and 0 < y < 600, "the hand is not in the visible 3D view"
    page.get_by_role("tab", name="Plots").first.wait_for(state="attached", timeout=10_000)
    # Space (focus on no text box) toggles Play/Pause
    assert _until(lambda: page.evaluate("document.activeElement === document.body"), 10)  # focus in no box
    playing = lab.loop.status().playing
    page.keyboard.press("Space")
    assert lab.loop.wait_for(lambda s: s.playing != playing, 10)
    page.close()

    phone = _open(browser, lab.url, viewport=(390, 844))
    phone.get_by_role("button", name="Expand panel Plots").first.click()
    phone.get_by_text("Elbow angle (deg)", exact=True).first.wait_for(timeout=10_000)
    plot = phone.get_by_text("Elbow angle (deg)", exact=True).first
    plot.scroll_into_view_if_needed()
    assert plot.is_visible()
    box = plot.bounding_box()
    assert box and 0 <= box["x"] < 390 and 0 <= box["y"] < 844
    # the metrics table, above the plots (visible: the page also holds the desktop layout's copy)
    assert _until(lambda: any(m.is_visible() for m in phone.get_by_text("rise 10–90 %").all()), 20)
    phone.close()


def test_a_lesson_runs_from_its_button_and_keeps_its_runs(browser, lab, tmp_path):
    """Presets → Lessons → Run lesson: both sides run at full speed and are kept under their
    labels, shown in the legend. Saves the walk-through view (static/walkthrough.png when
    ARMLAB_SCREENSHOT is set)."""
    from armlab.lab.lessons import BY_NAME

    lesson = BY_NAME["Gated vs ungated GSC (C4)"]
    page = _open(browser, lab.url, viewport=(1280, 800))
    page.get_by_role("tab", name="Presets").click()
    page.get_by_role("combobox", name="Lesson").click()
    page.get_by_role("option", name=lesson.name, exact=True).click()
    page.get_by_text(lesson.look_at[:40]).first.wait_for(timeout=10_000)
    page.get_by_role("button", name="Run lesson").click()
    labels = [side.label for side in lesson.sides]
    assert _until(lambda: [r.name for r in lab.shared.runs.runs()] == labels, 120), lab.shared.runs.runs()
    assert _until(lambda: all(n in _legend(page) for n in labels), 20), _legend(page)
    page.get_by_text(f"kept {', '.join(labels)}").first.wait_for(timeout=20_000)
    page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
    page.wait_for_timeout(1000)
    out = REPO / "static" / "walkthrough.png" if os.environ.get("ARMLAB_SCREENSHOT") else tmp_path / "walk.png"
    page.screenshot(path=str(out))
    assert out.stat().st_size > 10_000
    page.close()
