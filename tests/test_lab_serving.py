"""Serving costs less without changing what a tab receives.

The speed-ups on viser's private layout (armlab.lab.viser_speedup, armlab.lab.wake) are checked
against viser's own behaviour here, so a viser that changes underneath fails a test rather than
drawing something else. The CPU figures themselves: ``python -m armlab.harness.serve_bench``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
import viser
from viser import _messages as vm
from viser.infra._messages import Message

from armlab.harness.wsclient import TabPool
from armlab.lab import viser_speedup
from armlab.lab.plots import wire_array, wire_arrays
from armlab.lab.scene import MujocoScene
from armlab.lab.wake import Wakes
from armlab.plant import load_model
from waiting import until


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


@pytest.fixture
def pool():
    p = TabPool()
    yield p
    p.close_all()


def _serialized(message, fast: bool):
    buffers = []
    fn = type(message).as_serializable_dict if fast else Message.as_serializable_dict
    out = fn(message, buffers)
    return out, [bytes(b) for b in buffers]


MESSAGES = [
    vm.SetPositionMessage("/arm/body_forearm", (0.1, -0.2, 0.3)),
    vm.SetOrientationMessage("/arm/body_forearm", (1.0, 0.0, 0.0, 0.0)),
    vm.SetPositionMessage("/a", (1, 2, np.float32(3.5))),  # not plain floats: viser's own path
    vm.GuiUpdateMessage("u1", {"data": (np.arange(5, dtype=np.float32), np.ones(5, np.uint8))}),
    vm.GuiUpdateMessage("u2", {"data": (np.arange(10.0)[::2],)}),  # not contiguous: viser's own path
    vm.GuiUpdateMessage("u3", {"content": "**t = 1.00 s**", "visible": True, "order": 2, "x": None}),
    vm.GuiUpdateMessage("u4", {"value": np.float64(2.5), "options": ["a", "b"]}),  # a numpy scalar
    vm.SceneNodeUpdateMessage("/arm/tendon_flexor", {"points": np.zeros((15, 2, 3), np.float32)}),
    vm.SceneNodeUpdateMessage("/arm/tendon_flexor", {"colors": np.full((15, 2, 3), 200, np.uint8)}),
]


def test_the_direct_serializers_build_what_viser_builds():
    assert viser_speedup.apply_serializers()  # viser 1.1.1: installed (else this test says why it fails)
    assert getattr(vm.SetPositionMessage.as_serializable_dict, "armlab_fast", False)
    for m in MESSAGES:
        assert _serialized(m, fast=True) == _serialized(m, fast=False), m
    # a window as viser's producer encodes it: several messages sharing one buffer list
    fast, slow = [], []
    a = [type(m).as_serializable_dict(m, fast) for m in MESSAGES]
    b = [Message.as_serializable_dict(m, slow) for m in MESSAGES]
    assert a == b and [bytes(x) for x in fast] == [bytes(x) for x in slow]


def test_the_cast_with_its_hints_built_once_casts_as_viser_does(server):
    viser_speedup.apply()
    assert viser_speedup.viser_cast is not None  # viser 1.1.1: replaced, and viser's kept
    h = server.gui.add_markdown("x")
    ours = type(h)._cast_value_recursive
    assert ours is not viser_speedup.viser_cast
    cases = [(npt.NDArray[np.float32], [1, 2], "points"), (npt.NDArray[np.float64], (1.0, 2.0), "data"),
             (npt.NDArray[np.uint8], np.array([[0.5, 1.0, 0.0]]), "colors"), (str, "hi", "content"),
             (tuple[npt.NDArray[np.float64], ...], ([1.0], [2, 3]), "data"), (tuple[int, ...], (1, 2), "x")]
    for hint, value, name in cases:
        want, got = viser_speedup.viser_cast(h, hint, value, name), ours(h, hint, value, name)
        assert type(want) is type(got)
        for w, g in zip(want, got) if isinstance(want, tuple) else [(want, got)]:
            assert type(w) is type(g) and np.array_equal(w, g) and getattr(w, "dtype", None) == getattr(g, "dtype", None)
    h.content = "changed"
    assert h.content == "changed"


def test_the_windows_of_a_pass_wake_viser_s_loop_once(server, pool):
    seen = []
    server.on_client_connect(lambda c: seen.append(c))
    tabs = [pool.open(f"http://127.0.0.1:{server.get_port()}") for _ in range(3)]
    assert until(lambda: len(seen) == 3, timeout=10)
    notes = [c.gui.add_markdown("before") for c in seen]
    assert until(lambda: all("before" in t.markdown() for t in tabs), timeout=10)
    loop = server._websock_server._background_event_loop
    wakes_sent = []
    threadsafe = loop.call_soon_threadsafe
    loop.call_soon_threadsafe = lambda *a, **k: (wakes_sent.append(a[0]), threadsafe(*a, **k))[1]
    try:
        for client, note in zip(seen, notes):  # viser's own windows: a wake-up each
            with client.atomic():
                note.content = "atomic"
        assert len(wakes_sent) == 3
        assert until(lambda: all("atomic" in t.markdown() for t in tabs), timeout=5)
        wakes_sent.clear()
        wakes = Wakes(every=8)  # more windows than the three: woken at the end only
        for client, note in zip(seen, notes):
            with wakes.window(client):
                note.content = "after"
                assert client._websock_connection.get_message_buffer().atomic_counter == 1
        assert wakes_sent == []  # closed, not yet woken
        wakes.wake()
        assert len(wakes_sent) == 1  # one for the three
        assert until(lambda: all("after" in t.markdown() for t in tabs), timeout=5)
        assert all(c._websock_connection.get_message_buffer().atomic_counter == 0 for c in seen)
        wakes.wake()  # nothing due: no wake-up
        assert len(wakes_sent) == 1
        wakes_sent.clear()
        wakes = Wakes(every=2)  # a wake-up every two windows on the way
        for client, note in zip(seen, notes):
            with wakes.window(client):
                note.content = "again"
        assert len(wakes_sent) == 1
        wakes.wake()
        assert len(wakes_sent) == 2
        assert until(lambda: all("again" in t.markdown() for t in tabs), timeout=5)
    finally:
        loop.call_soon_threadsafe = threadsafe


def test_a_wakes_window_on_an_unknown_layout_is_viser_s_own_atomic():
    class Target:  # no message buffer where viser 1.1.1 keeps it
        entered = 0

        def atomic(self):
            import contextlib

            @contextlib.contextmanager
            def cm():
                Target.entered += 1
                yield
            return cm()

    wakes = Wakes()
    with wakes.window(Target()):
        pass
    wakes.wake()
    assert Target.entered == 1


def test_many_series_go_in_the_wire_form_each_would_alone():
    rng = np.random.default_rng(3)
    n = 101
    series = [np.round(np.arange(n) * 0.1, 2), rng.normal(size=n), np.zeros(n), (rng.random(n) > 0.5) * 1.0,
              np.r_[np.full(n - 1, 75.0), 300.0], np.r_[np.full(n - 1, -40.0), 2.0],
              np.r_[rng.normal(size=n - 1), np.nan], np.full(n, 1e6)]
    got, want = wire_arrays(series), [wire_array(y) for y in series]
    assert [g.dtype for g in got] == [w.dtype for w in want]
    assert {g.dtype for g in got} == {np.dtype(np.float32), np.dtype(np.uint8), np.dtype(np.int16)}
    assert all(np.array_equal(g, w, equal_nan=True) and g.flags.c_contiguous for g, w in zip(got, want))
    uneven = wire_arrays([np.zeros(3), np.ones(4) * 0.5])  # not one length: one at a time
    assert [u.dtype for u in uneven] == [np.uint8, np.float32]


def test_a_forearm_turning_about_its_origin_sends_its_orientation_alone(server):
    model, index = load_model(None)
    scene = MujocoScene(server, model, index)
    forearm = model.body("forearm").id
    name = scene.bodies[forearm].name
    sent = []
    api = scene.bodies[forearm]._impl.api
    queue = api._queue_scene_message
    api._queue_scene_message = lambda m: (sent.append(m), queue(m))[1]
    scene.update(0.5, 0.5, (0.2, 0.2), False)
    before = scene.data.xpos[forearm].tolist()
    sent.clear()
    scene.update(0.8, 0.5, (0.2, 0.2), False)
    poses = {type(m).__name__ for m in sent if getattr(m, "name", None) == name}
    assert "SetOrientationMessage" in poses
    assert ("SetPositionMessage" in poses) == (scene.data.xpos[forearm].tolist() != before)
    assert np.allclose(scene.bodies[forearm].wxyz, scene.data.xquat[forearm])  # the handle shows the pose


@pytest.mark.parametrize("controller", ["epc", "epc-gsc"])  # without and with the PID's columns
def test_the_live_charts_carry_what_the_per_chart_path_computes(server, controller):
    from armlab import params as P
    from armlab.lab.loop import LabLoop
    from armlab.lab.plots import CHARTS, LIVE_POINTS, LivePlots, _thinned

    loop = LabLoop(P.resolve({}), controller=controller)
    loop._reset_run()
    loop.set_program("steps", other_deg=30.0, period_s=1.0)
    loop._drain()
    loop._advance(2500)  # 2.5 s of steps: every curve moves
    columns, rows = loop.record.table(1001)
    plots = LivePlots(server)
    plots.show(columns, rows, live=True)
    thinned = _thinned(columns, rows, LIVE_POINTS)
    for key, (_, curves) in CHARTS.items():
        want = wire_arrays(list(plots._chart_data(curves, columns, thinned)))
        got = plots.handles[key]._impl.props.data
        assert len(got) == len(want) == 1 + len(curves)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype and np.array_equal(g, w, equal_nan=True), key
    assert any(np.ptp(g) > 0 for g in plots.handles["angle"]._impl.props.data[1:])  # not all flat
