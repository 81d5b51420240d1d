"""What a tab receives: few bytes, nothing redundant (bandwidth for a classroom's Wi-Fi).

Properties only, no timing: live plots go as float32 with fewer points than a chart has pixels,
thinned on a grid fixed in simulated time, whole-number series as bytes; a paused arm
sends no plot or scene data; an unmoved arm, an unchanged tendon colour or label is not resent.
The rates themselves are measured by ``armlab bench --clients N`` (bytes per tab by kind).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import viser

from armlab.harness.wsclient import TabPool
from armlab.lab.app import LabApp
from armlab.lab.plots import LIVE_POINTS, thin, wire_array
from armlab.lab.scene import STILL_RAD, MujocoScene
from armlab.plant import load_model
from waiting import until as _until

QUIET_S = 1.0  # an observation window: long enough for several pump passes (10-20 Hz)


@pytest.fixture
def pool():
    p = TabPool()
    yield p
    p.close_all()


def test_thinning_keeps_a_fixed_time_grid_and_the_newest_row():
    t = np.round(np.arange(0, 30.0, 0.01), 2)
    rows = np.stack([t, np.sin(t)], axis=1)
    window = 1001  # the live window: 10 s of 10 ms rows
    a = thin(rows[500:500 + window], 0, 120)
    b = thin(rows[537:537 + window], 0, 120)  # the window scrolled on by 37 rows
    assert len(a) <= 120 + 1 and len(b) <= 120 + 1
    assert a[-1, 0] == rows[500 + window - 1, 0] and b[-1, 0] == rows[537 + window - 1, 0]  # reaches now
    # a point kept in both windows is the same point: nothing wanders as the plot scrolls
    shared = (a[:-1, 0] >= b[0, 0])
    assert shared.sum() > 50
    assert set(a[:-1, 0][shared]) <= set(b[:, 0])
    assert len(thin(rows[:50], 0, 120)) == 50  # short windows are not thinned


def test_series_go_as_float32_or_as_small_whole_numbers():
    smooth = np.sin(np.linspace(0, 3, 200))
    assert wire_array(smooth).dtype == np.float32
    assert np.allclose(wire_array(smooth), smooth, rtol=1e-6, atol=1e-7)
    flag = np.repeat([0.0, 1.0, 0.0], 70)  # the PID strip, a signal at zero
    assert wire_array(flag).dtype == np.uint8 and (wire_array(flag) == flag).all()
    assert wire_array(np.array([-40.0, 300.0])).dtype == np.int16
    assert wire_array(np.array([75.0, 30.5])).dtype == np.float32
    assert wire_array(np.array([1.0, np.nan])).dtype == np.float32  # a gap stays a gap


def test_live_plots_arrive_as_float32_with_fewer_points_than_pixels(pool):
    app = LabApp(port=0, controller="epc", mode="sandbox", max_sessions=2).start()
    try:
        tab = pool.open(app.url)
        assert _until(lambda: app.sessions())
        (session,) = app.sessions().values()
        session.loop.set_speed(5.0)  # a live window longer than LIVE_POINTS rows, soon
        assert session.loop.wait_for(lambda s: s.snapshot.time > 3 * LIVE_POINTS * 0.01, 30)
        chart = session.plots.handles["angle"]
        assert _until(lambda: len(chart.data[0]) > LIVE_POINTS // 2)
        sent = chart.data
        assert len(sent[0]) <= LIVE_POINTS + 1
        assert all(d.dtype in (np.float32, np.uint8, np.int16) for d in sent) and sent[0].dtype == np.float32
        # on the wire: the x array takes 4 bytes a point
        g = next(g for g in tab.state.gui.values() if g.props.get("title") == chart.title)
        assert _until(lambda: isinstance(g.props["data"][0], (bytes, bytearray))
                      and len(g.props["data"][0]) == 4 * len(chart.data[0]))
        assert session.plots.handles["drive"].data[-1].dtype == np.uint8  # EPC's PID term: zeros, a byte each
    finally:
        app.stop()


def test_a_paused_arm_sends_no_plot_or_scene_data(pool):
    app = LabApp(port=0, controller="epc", mode="sandbox", max_sessions=2).start()
    try:
        tab = pool.open(app.url, count_kinds=True)
        assert _until(lambda: app.sessions())
        (session,) = app.sessions().values()
        assert _until(lambda: len(tab.state.frames) > 3 and len(tab.state.plots) > 3)
        session.loop.pause()
        assert session.loop.wait_for(lambda s: not s.playing, 10)
        time.sleep(QUIET_S)  # the last frame and refresh after the pause reach the tab
        before = dict(tab.state.bytes_by_kind)
        frames, plots = len(tab.state.frames), len(tab.state.plots)
        time.sleep(QUIET_S)
        after = tab.state.bytes_by_kind
        assert len(tab.state.frames) == frames and len(tab.state.plots) == plots
        for kind in ("plot data", "scene pose", "scene node update"):
            assert after.get(kind, 0) == before.get(kind, 0), kind
        session.loop.play()  # and it streams again
        assert _until(lambda: len(tab.state.plots) > plots and len(tab.state.frames) > frames)
    finally:
        app.stop()


def test_an_unmoved_arm_and_unchanged_colours_are_not_resent(pool):
    model, index = load_model(None)
    server = viser.ViserServer(port=0, verbose=False)
    try:
        tab = pool.open(f"http://127.0.0.1:{server.get_port()}", count_kinds=True)
        assert _until(lambda: server.get_clients())
        scene = MujocoScene(server, model, index)
        assert scene.update(0.5, 1.0, (0.3, 0.1), payload_visible=False)
        assert _until(lambda: tab.state.frames)

        def settled():
            n = (len(tab.state.frames), dict(tab.state.bytes_by_kind))
            time.sleep(0.3)
            return n == (len(tab.state.frames), dict(tab.state.bytes_by_kind)) and n

        frames, kinds = _until(settled)
        # the same pose, a move below STILL_RAD, the same tint: nothing
        assert not scene.update(0.5, 1.0, (0.3, 0.1), payload_visible=False)
        assert not scene.update(0.5 + 0.5 * STILL_RAD, 1.0, (0.3001, 0.1), payload_visible=False)
        server.flush()
        assert settled() == (frames, kinds)
        # a new tint alone: the tendon's colours, no pose
        assert not scene.update(0.5, 1.0, (0.9, 0.1), payload_visible=False)
        assert _until(lambda: tab.state.bytes_by_kind.get("scene node update", 0) > kinds.get("scene node update", 0))
        assert len(tab.state.frames) == frames
        # a real move: a frame
        assert scene.update(0.5 + math.radians(2.0), 1.0, (0.9, 0.1), payload_visible=False)
        assert _until(lambda: len(tab.state.frames) > frames)
    finally:
        server.stop()
