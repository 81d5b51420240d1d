"""Headless smoke test of the lab server: the loop, its command path, the plots, shutdown.

No browser: the GUI's callbacks are driven server-side (assigning a handle's value runs its
callbacks as a browser change would), and the loop is commanded exactly as the GUI commands it.
No timing assertions: the machines are shared and noisy.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from armlab import params as P
from armlab.controllers import CONTROLLERS
from armlab.controllers.base import Controller
from armlab.lab import exchange
from armlab.lab.app import LabApp
from armlab.lab.loop import LabLoop, LabStatus
from armlab.sim import Snapshot
from armlab.trial import run_trial
from waiting import until as _wait


@pytest.fixture
def app():
    before = set(threading.enumerate())
    lab = LabApp(host="127.0.0.1", port=0, controller="epc").start()
    yield lab
    lab.stop()
    # every thread the lab started is gone
    assert _wait(lambda: not (set(t for t in threading.enumerate() if t.is_alive()) - before), 10.0), \
        [t.name for t in set(threading.enumerate()) - before]


def test_server_runs_commands_and_plots(app):
    assert app.port > 0 and app.url.startswith("http://127.0.0.1:")
    loop = app.loop
    assert not loop.status().playing
    loop.set_speed(10.0)
    loop.play()
    assert loop.wait_for(lambda s: s.snapshot.time > 2.0, 30)
    s = loop.status()
    assert s.playing and s.controller == "epc"
    assert abs(s.snapshot.angle_deg - s.target_deg) < 10.0, "EPC should bring the arm near 75 deg"

    # plots stream from the rolling window and grow
    assert _wait(lambda: len(app.plots.handles["angle"].data[0]) > 50)
    t_last = app.plots.handles["angle"].data[0][-1]
    assert _wait(lambda: app.plots.handles["angle"].data[0][-1] > t_last)
    assert app.frames > 0 and app.plot_updates > 0

    # the target slider, driven as the browser drives it: the loop retargets, the arm follows
    app.controls.params["target_deg"].value = 40.0
    assert loop.wait_for(lambda s: s.target_deg == 40.0, 5)
    assert loop.wait_for(lambda s: abs(s.snapshot.angle_deg - 40.0) < 10.0, 30)
    assert loop.status().values["target_deg"] == 40.0
    assert _wait(lambda: app.plots.curve("angle", "target")[-1] == pytest.approx(40.0))  # target curve

    # a refused value never reaches the loop
    with pytest.raises(P.ParamError):
        loop.set_param("target_deg", 500)
    with pytest.raises(P.ParamError):
        loop.set_param("no_such_param", 1)

    # run trial: reset, full speed, the whole trial in the plots
    loop.run_trial(2.0)
    assert loop.wait_for(lambda s: s.whole_run and not s.trial_running, 30)
    assert loop.status().snapshot.time == pytest.approx(2.0, abs=1e-6)
    assert _wait(lambda: app.plots.handles["angle"].data[0][0] == 0.0
                 and app.plots.handles["angle"].data[0][-1] == pytest.approx(2.0, abs=0.011))
    metrics = loop.step_metrics()
    assert metrics is not None
    assert metrics["final_angle_deg"] == pytest.approx(loop.status().snapshot.angle_deg, abs=0.1)

    # keep the run: it is named, and its curve is drawn under that name beside the live one
    columns, rows = loop.record.table()
    kept = app.shared.runs.keep(columns, rows, "epc", loop.status().values, loop.step_metrics())
    assert kept.name.startswith("epc · ") and "target_deg=40" in kept.name
    assert _wait(lambda: kept.name in [s.get("label") for s in app.plots.handles["angle"].series])
    assert app.plots.curve("angle", kept.name)[-1] == pytest.approx(np.degrees(rows[-1, columns.index("angle")]))
    text = kept.csv()
    assert text.startswith("# armlab run: epc") and "# param target_deg = 40 deg" in text

    # the CSV has the columns of `armlab run --csv` for the same controller
    columns, rows = loop.run_table()
    headless = run_trial(P.resolve({"target_deg": 40.0}), "epc", 0.01)
    assert columns == headless.columns + ["applied_torque"]  # the push or drag torque, N·m
    assert columns[: len(Snapshot.columns())] == Snapshot.columns()
    text = exchange.run_csv(columns, rows)
    assert text.splitlines()[0] == ",".join(columns) and len(text.splitlines()) == len(rows) + 1


def test_divergence_pauses_and_reset_recovers(app):
    loop = app.loop
    loop.set_controller("constant")
    loop.set_param("constant.flexor", 1.0)  # full flexor against a silent extensor
    loop.set_param("constant.extensor", 0.0)
    loop.set_speed(10.0)
    loop.play()
    assert loop.wait_for(lambda s: s.diverged, 30), "this setting should leave the joint range"
    s = loop.status()
    assert not s.playing and s.paused_reason
    assert loop.alive
    loop.set_param("constant.flexor", 0.2)
    loop.reset()
    assert loop.wait_for(lambda s: not s.diverged and not s.paused_reason and s.snapshot.time == 0.0, 5)
    loop.play()
    assert loop.wait_for(lambda s: s.snapshot.time > 0.5, 30)


class _Boom(Controller):
    name = "boom"
    summary = "fails on its third step"

    def reset(self, values, model_path=None):
        self.n = 0

    def compute(self, snap):
        self.n += 1
        if self.n > 2:
            raise RuntimeError("deliberate test failure")
        return 0.1, 0.1


def test_controller_error_pauses_not_crashes(monkeypatch):
    monkeypatch.setitem(CONTROLLERS, "boom", _Boom)
    loop = LabLoop(controller="constant").start()
    try:
        loop.set_controller("boom")
        loop.play()
        assert loop.wait_for(lambda s: bool(s.paused_reason), 10)
        s = loop.status()
        assert "deliberate test failure" in s.paused_reason and not s.playing and loop.alive
        assert any("Controller failed" in e.title for e in loop.pop_events())
        loop.set_controller("constant")
        loop.play()
        assert loop.wait_for(lambda s: s.playing and s.snapshot.time > 0.2, 10)
    finally:
        loop.stop()
    assert not loop.alive


def test_parameter_commands_apply_between_steps():
    loop = LabLoop(controller="constant").start()
    try:
        loop.set_params({"target_deg": 60.0, "payload_kg": 0.5}, controller="epc")
        loop.flush()
        s = loop.status()
        assert s.controller == "epc" and s.values["payload_kg"] == 0.5 and s.target_deg == 60.0
        loop.step(5)
        loop.flush()
        assert loop.status().snapshot.time == pytest.approx(0.005)
        loop.pulse(5.0, 0.05)  # a push, applied by the loop thread through qfrc_applied
        loop.step(10)
        loop.flush()
        assert loop.status().pulse_active
        loop.set_program("steps", other_deg=30.0, period_s=1.0)
        loop.set_speed(10.0)
        loop.play()
        assert loop.wait_for(lambda s: s.target_deg == 30.0, 20)  # second half of the period
    finally:
        loop.stop()


def test_params_upload_is_validated():
    names = set(CONTROLLERS)
    good = exchange.params_json(P.defaults(), "epc")
    values, controller = exchange.parse_params_json(good, names)
    assert controller == "epc" and values == P.defaults()
    bad = json.dumps({"values": {"target_deg": 500, "bogus": 1, "payload_kg": "heavy"}, "controller": "x"})
    with pytest.raises(P.ParamError) as err:
        exchange.parse_params_json(bad, names)
    msg = str(err.value)
    assert "target_deg" in msg and "bogus" in msg and "payload_kg" in msg and "'x'" in msg
    with pytest.raises(P.ParamError):
        exchange.parse_params_json(b"not json", names)


def test_scene_draws_another_model_in_the_same_naming(tmp_path):
    """Every geom type the MJCF uses gets a node; nothing depends on the elbow's own shapes."""
    import numpy as np
    import viser

    from armlab.lab.scene import MujocoScene
    from armlab.plant import default_model_path, load_model

    xml = default_model_path().read_text()
    xml = xml.replace('<camera name="overview" pos="0.25 -0.9 0.1" xyaxes="1 0.25 0 0 0 1"/>',
                      '<geom name="floor" type="plane" size="0.5 0.5 0.01" pos="0 0 -0.5"/>')
    xml = xml.replace('type="capsule" fromto="0 0 -0.03 0 0 -0.25" size="0.026"',
                      'type="box" pos="0 0 -0.14" size="0.02 0.02 0.11"')
    xml = xml.replace('<geom name="hand" type="ellipsoid"', '<geom name="hand" type="mesh" mesh="tetra"')
    xml = xml.replace("<worldbody>", '<asset><mesh name="tetra" vertex="0 0 0  0.04 0 0  0 0.04 0  0 0 0.04"/>'
                      "</asset>\n  <worldbody>")
    path = tmp_path / "variant.xml"
    path.write_text(xml)
    model, index = load_model(path)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = MujocoScene(server, model, index)
        kinds = {int(model.geom_type[g]) for g in scene.geoms}
        assert len(kinds) >= 6  # plane, sphere, capsule, box, cylinder, mesh (+ ellipsoid gone)
        forearm = scene.bodies[model.body("forearm").id]
        scene.update(0.0, 1.0, (0.1, 0.9), payload_visible=False)
        before = np.array(forearm.wxyz)
        scene.update(1.2, 1.0, (0.1, 0.9), payload_visible=True)
        assert np.abs(np.array(forearm.wxyz) - before).max() > 0.1
        payload_geom = model.geom("payload").id
        assert all(h.visible for h in scene.geoms[payload_geom])
        # a payload EPC is not told about is drawn in its own colour, never the target ghost's
        from armlab.lab.scene import GHOST_RGB, UNKNOWN_PAYLOAD_RGB
        known = tuple(scene.geoms[payload_geom][0].color)
        scene.update(1.2, 1.0, (0.1, 0.9), payload_visible=True, payload_unknown=True)
        unknown = tuple(scene.geoms[payload_geom][0].color)
        assert unknown == UNKNOWN_PAYLOAD_RGB and unknown != known and unknown != tuple(GHOST_RGB)
        assert len(scene.tendons) == model.ntendon
        loop = LabLoop(model_path=path).start()  # the simulation takes the same file
        loop.play()
        assert loop.wait_for(lambda s: s.snapshot.time > 0.1, 10)
        loop.stop()
    finally:
        server.stop()


def test_no_parameter_value_ends_the_loop():
    """Every declared parameter at both ends of its range, mid-run: paused or refused, never dead."""
    loop = LabLoop(controller="epc").start()
    try:
        loop.set_speed(10.0)
        for p in P.PARAMS:
            for v in (p.lo, p.hi, p.default):
                loop.play()
                loop.set_param(p.name, v)
                loop.step(20)
            loop.flush()
            assert loop.alive, p.name
        for name in CONTROLLERS:
            loop.set_controller(name)
        loop.set_params({})  # back to the defaults
        loop.play()
        assert loop.wait_for(lambda s: s.playing and not s.diverged and s.snapshot.time > 0.2, 20)
    finally:
        loop.stop()


def test_the_lab_shows_when_the_pid_acts_and_what_it_adds(app):
    """Status line, the angle plot's strip and the PID term: off while EPC drives the rise, on
    (and in which band) once the gate opens; nothing of it for a controller without a PID."""
    from armlab.lab.gui import status_text
    from armlab.presets import PRESETS

    loop = app.loop
    loop.run_trial(0.5)
    assert loop.wait_for(lambda s: s.whole_run and not s.trial_running, 30)
    assert loop.status().pid_band == -1 and "PID" not in status_text(loop.status())
    assert _wait(lambda: len(app.plots.curve("angle", "PID engaged")) > 10)
    assert not app.plots.curve("angle", "PID engaged").any() and not app.plots.curve("drive", "PID term").any()

    p = PRESETS["fig7-model-error"]
    loop.set_params(dict(p.values), p.controller)
    loop.run_trial(0.2)  # still rising: EPC alone
    assert loop.wait_for(lambda s: s.whole_run and not s.trial_running and s.controller == "epc-gsc", 30)
    assert loop.status().pid_band == 0 and "PID off" in status_text(loop.status())
    loop.run_trial(4.0)
    assert loop.wait_for(lambda s: s.whole_run and not s.trial_running and s.snapshot.time > 3.9, 30)
    s = loop.status()
    assert s.pid_band in (1, 2, 3) and "PID **on, " in status_text(s)
    columns, rows = loop.run_table()
    band, pid = rows[:, columns.index("ctrl.band")], rows[:, columns.index("ctrl.pid")]
    # the whole trial, in both charts (the pump assigns one chart after the other)
    assert _wait(lambda: len(app.plots.curve("angle", "PID engaged")) == len(band)
                 and len(app.plots.curve("drive", "PID term")) == len(pid))
    flag = app.plots.curve("angle", "PID engaged")
    assert flag[0] == 0.0 and set(flag.tolist()) == {0.0, 1.0}
    assert len(flag) == len(band) and (flag == (band > 0)).all()
    assert app.plots.curve("drive", "PID term") == pytest.approx(pid) and pid[-1] != 0.0


def test_a_push_gets_its_own_metrics_and_leaves_the_step_alone():
    loop = LabLoop(controller="epc").start()
    try:
        loop.step(4000)  # 4 s at once, unpaced: the machine's load does not matter
        loop.flush(60)
        before = loop.step_metrics()
        assert loop.disturbance_metrics() is None
        loop.pulse(-15.0, 0.2)
        loop.step(4000)
        loop.flush(60)
        push = loop.disturbance_metrics()
        assert push is not None and push["peak_deviation_deg"] > 1.0
        after = loop.step_metrics()
        # the step's metrics stop where the push began: the knock shows in the push's own numbers
        assert after["overshoot_pct"] == pytest.approx(before["overshoot_pct"], abs=1.0)
        assert after["oscillations"] == before["oscillations"]
        loop.reset()
        loop.flush()
        assert loop.disturbance_metrics() is None  # a new run has had no push
    finally:
        loop.stop()


def test_tiny_and_huge_values_are_labelled_readably():
    from armlab.lab.gui import labelled_value, readable

    assert readable(1.2e-7) == "1.2e-7" and readable(1e6) == "1e6" and readable(0.25) == "0.25"
    gain, units = P.BY_NAME["gsc.global_gain"], P.BY_NAME["gsc.error_units_per_rad"]
    assert labelled_value(gain, 1.2e-7).endswith("= 1.2e-7")
    assert labelled_value(units, 1e6).endswith("= 1e6")
    assert "=" not in labelled_value(P.BY_NAME["target_deg"], 75.0)  # the box shows 75 readably


def test_a_run_copied_while_the_controller_changes_is_of_one_run():
    """Keep, download and lessons copy the run from the GUI's thread while the loop may restart
    it: the rows' controller columns must be those of the controller the copy names."""
    loop = LabLoop(controller="epc").start()
    try:
        loop.set_speed(10.0)
        loop.play()
        stop = threading.Event()

        def switch():
            names = ("epc", "fepc", "epc-gsc")
            for k in range(400):
                if stop.is_set():
                    return
                loop.set_controller(names[k % len(names)])
                time.sleep(0.002)

        switcher = threading.Thread(target=switch)
        switcher.start()
        copies = []
        try:
            while switcher.is_alive():
                copies.append(loop.current_run())
        finally:
            stop.set()
            switcher.join()
        signals = {}
        for name in ("epc", "fepc", "epc-gsc"):
            ctrl = CONTROLLERS[name]()
            ctrl.reset(P.resolve({}), None)
            signals[name] = {f"ctrl.{k}" for k in ctrl.signals()}
        assert signals["epc"] != signals["fepc"] != signals["epc-gsc"]
        seen = set()
        for run in copies:
            want = signals[run.controller]
            have = {c for c in run.columns if c.startswith("ctrl.")}
            assert have == want, (run.controller, sorted(have))
            assert run.rows.shape[1] == len(run.columns)
            seen.add(run.controller)
        assert len(seen) >= 2, "the controller never changed while copying"
    finally:
        loop.stop()


@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_lab_stepping_is_the_headless_trial_row_by_row(controller):
    """The lab's loop steps the arm exactly as ``armlab run`` does: the same rows, bit for bit,
    however its steps are cut into turns (the pacing hands it uneven chunks)."""
    # a payload EPC is not told about: the GSC family's PID engages and works in its bands
    values = P.resolve({"target_deg": 60.0, "initial_deg": 10.0, "model_error.payload_kg": 0.5})
    steps = 3000
    loop = LabLoop(values, controller=controller)
    for n in (1, 9, 10, 333, 17, steps - 370):
        loop._advance(n)
    assert loop.sim.time == pytest.approx(steps * loop.dt)
    columns, rows = loop.record.table()
    trial = run_trial(values, controller, steps * loop.dt, record_every=loop.record_every)
    keep = [columns.index(c) for c in trial.columns]
    assert len(rows) == len(trial.data) == steps // loop.record_every + 1
    assert np.array_equal(rows[:, keep], trial.data, equal_nan=True)
    assert np.all(rows[:, columns.index("lab.target_deg")] == 60.0)
    if "ctrl.gate_open" in columns:  # the comparison covered the PID acting, not only EPC
        assert rows[:, columns.index("ctrl.gate_open")].any()
        assert rows[:, columns.index("ctrl.band")].max() >= 2


def test_a_published_status_is_a_whole_frozen_lab_status():
    """The loop builds its status without LabStatus's __init__: still every field, still frozen."""
    import dataclasses

    loop = LabLoop(controller="epc-gsc")
    loop._advance(20)
    loop._publish()
    s = loop.status()
    assert LabStatus(**vars(s)) == s and set(vars(s)) == {f.name for f in dataclasses.fields(LabStatus)}
    assert s.steps == 20 and s.snapshot.time == pytest.approx(0.02)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.steps = 0
