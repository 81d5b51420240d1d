"""The lab under faults and bad input, with stand-in browser tabs (viser's wire protocol).

Behaviour only, no timing: sessions stay independent, closed tabs free their session, bad
input is refused with a message and the setting stays, a failing session pauses alone, and
nothing a tab does leaves a thread behind or stops the others.
"""

from __future__ import annotations

import json
import threading
import time

import pytest

from armlab import params as P
from armlab.controllers import CONTROLLERS
from armlab.lab import exchange
from armlab.lab.app import LabApp
from armlab.harness.wsclient import TabPool
from waiting import until as _until

TARGET = "Target angle (deg)"


def _lab_threads() -> list[str]:
    return sorted(t.name for t in threading.enumerate() if t.name.startswith("armlab-") and t.name != "armlab-tabs")


@pytest.fixture
def pool():
    p = TabPool()
    yield p
    p.close_all()


@pytest.fixture
def sandbox():
    # paused on arrival: these tests check that one tab's Play reaches only its own arm
    app = LabApp(port=0, controller="epc", mode="sandbox", max_sessions=3, autoplay=False).start()
    yield app
    app.stop()


def open_tab(pool, app):
    """A new tab and the session built for it."""
    before = set(app.sessions())
    tab = pool.open(app.url)
    assert _until(lambda: set(app.sessions()) - before and tab.find("Play")
                  and tab.find("Upload parameters (JSON)")), "no session for the new tab"
    (cid,) = set(app.sessions()) - before
    return tab, app.sessions()[cid]


def _titles(tab) -> list[str]:
    return [t for t, _ in tab.state.notifications]


class _Boom:
    """A controller that raises on its first step."""

    groups = ()
    summary = "raises"

    def reset(self, values, model_path=None):
        pass

    def initial_activation(self):
        return (0.1, 0.1)

    def signals(self):
        return {}

    def compute(self, snap):
        raise RuntimeError("deliberate classroom failure")


def test_sandbox_sessions_are_independent_limited_and_freed(pool, sandbox):
    threads_before = _lab_threads()
    a, sa = open_tab(pool, sandbox)
    b, sb = open_tab(pool, sandbox)
    assert sa.loop is not sb.loop and sa.target is not sb.target
    pool.call(a.set_value(TARGET, 40.0))
    pool.call(a.click("Play"))
    assert sa.loop.wait_for(lambda s: s.target_deg == 40.0 and s.playing, 10)
    sb.loop.flush()
    assert sb.loop.status().target_deg == P.BY_NAME["target_deg"].default and not sb.loop.status().playing
    assert _until(lambda: a.state.frames and a.state.plots)  # A's page is drawn
    # B's page shows B's paused arm: its status line never says Running
    assert not any("Running" in m for m in b.markdown())

    c, sc = open_tab(pool, sandbox)
    full = pool.open(sandbox.url)  # the 4th tab of 3
    assert _until(lambda: full.state.modals == ["The lab is full"])
    assert _until(lambda: any("full (3 sessions)" in m for m in full.markdown()))
    assert len(sandbox.sessions()) == 3 and sandbox.refused == 1 and len(sandbox.group) == 3

    pool.close(a)
    assert _until(lambda: len(sandbox.sessions()) == 2)
    assert _until(lambda: sa.closed and not sa.loop.alive and len(sandbox.group) == 2)
    assert sb.loop.alive and sc.loop.alive
    pool.close(full)
    d, sd = open_tab(pool, sandbox)  # the freed place is served again
    assert sd.loop.alive
    for t in (b, c, d):
        pool.close(t)
    assert _until(lambda: not sandbox.sessions() and len(sandbox.group) == 0)
    sandbox.stop()
    assert _lab_threads() == [n for n in threads_before
                              if n not in ("armlab-pump", "armlab-sim-group", "armlab-build", "armlab-loop-host",
                                        "armlab-loop-send")]
    assert not sandbox.group.alive  # the loop process ended with the lab


def test_a_tab_whose_arm_cannot_be_made_is_told_why(pool, sandbox, monkeypatch):
    def fail(*args, **kwargs):
        raise RuntimeError("no arm today")

    monkeypatch.setattr(sandbox.group, "new_loop", fail)
    tab = pool.open(sandbox.url)
    assert _until(lambda: tab.state.modals == ["Your arm could not be started"])
    assert _until(lambda: any("no arm today" in m and "Reload" in m for m in tab.markdown()))
    assert not sandbox.sessions()
    monkeypatch.undo()
    again, s = open_tab(pool, sandbox)  # the next tab is served as usual
    assert s.loop.alive


def test_disconnect_mid_update_mid_trial_mid_download(pool, sandbox, capfd):
    witness, sw = open_tab(pool, sandbox)
    pool.call(witness.click("Play"))
    assert sw.loop.wait_for(lambda s: s.playing, 10)

    # mid-update: a burst of slider values, then gone without waiting
    t1, s1 = open_tab(pool, sandbox)

    async def burst_and_leave():
        for i in range(50):
            await t1.set_value(TARGET, 20.0 + i)
    pool.call(burst_and_leave())
    pool.close(t1)

    # mid-trial: a one-minute trial, then gone while it runs
    t2, s2 = open_tab(pool, sandbox)
    pool.call(t2.set_value("Trial length (s)", 60.0))
    assert _until(lambda: s2.controls.trial_len.value == 60.0)
    pool.call(t2.click("Run trial"))
    assert s2.loop.wait_for(lambda s: s.trial_running, 10)
    pool.close(t2)
    assert _until(lambda: s2.closed and not s2.loop.alive)

    # mid-download: ask for the CSV, gone before it arrives
    t3, s3 = open_tab(pool, sandbox)
    pool.call(t3.click("Play"))
    assert s3.loop.wait_for(lambda s: s.snapshot.time > 0.2, 10)
    pool.call(t3.click("Download run (CSV)"))
    pool.close(t3)

    assert _until(lambda: set(sandbox.sessions().values()) == {sw})
    for s in (s1, s2, s3):
        assert _until(lambda: s.closed and not s.loop.alive)
    t_before = sw.loop.status().snapshot.time
    assert sw.loop.wait_for(lambda s: s.snapshot.time > t_before + 0.2, 10), "the other session stalled"
    fresh, sf = open_tab(pool, sandbox)  # the server still serves new tabs
    assert sf.loop.alive and sw.loop.status().playing
    assert "Traceback" not in capfd.readouterr().err


def test_slider_storm_does_not_stall_the_loop_or_others(pool, sandbox):
    stormer, ss = open_tab(pool, sandbox)
    witness, sw = open_tab(pool, sandbox)
    pool.call(stormer.click("Play"))
    pool.call(witness.click("Play"))
    assert sw.loop.wait_for(lambda s: s.playing, 10) and ss.loop.wait_for(lambda s: s.playing, 10)
    t0 = sw.loop.status().snapshot.time

    async def storm():  # hundreds of updates as fast as the socket takes them
        for i in range(600):
            await stormer.set_value(TARGET, 30.0 + (i % 90) + 0.1)
        await stormer.set_value(TARGET, 55.5)

    def from_threads(k):  # and the callbacks driven from threads, as viser's pool does
        handle = ss.controls.params["target_deg"]
        for i in range(150):
            handle.value = 10.0 + k + (i % 50)

    threads = [threading.Thread(target=from_threads, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    pool.call(storm(), timeout=60)
    for t in threads:
        t.join(30)
    assert _until(lambda: ss.controls.params["target_deg"].value == 55.5)
    # the newest value wins, though callbacks ran out of order in a pool
    assert ss.loop.wait_for(lambda s: s.target_deg == 55.5, 15), ss.loop.status().target_deg
    assert ss.loop.flush(10) and ss.loop.alive and ss.loop.status().playing
    assert sw.loop.status().snapshot.time > t0 and sw.loop.status().playing
    assert sw.loop.status().target_deg == P.BY_NAME["target_deg"].default  # untouched by the storm


EXTREMES = {
    "zero force": {"flexor.max_isometric_force": 0.0, "extensor.max_isometric_force": 0.0},
    "maximal force": {"flexor.max_isometric_force": 5000.0, "extensor.max_isometric_force": 5000.0},
    "tiny fibers": {"flexor.optimal_fiber_length": 0.01, "extensor.optimal_fiber_length": 0.01},
    "huge fibers": {"flexor.optimal_fiber_length": 0.5, "extensor.optimal_fiber_length": 0.5,
                    "flexor.tendon_slack_length": 0.5, "extensor.tendon_slack_length": 0.5},
    "max payload, zero friction": {"payload_kg": 10.0, "friction_loss": 0.0, "model_error.payload_kg": 5.0},
    "gains at limits": {k: P.BY_NAME[k].hi for k in P.BY_NAME if k.startswith(("gsc.", "fepc."))},
    "every parameter at its minimum": {p.name: p.lo for p in P.PARAMS},
    "every parameter at its maximum": {p.name: p.hi for p in P.PARAMS},
}


@pytest.mark.parametrize("controller", ["epc", "epc-gsc", "fepc"])
def test_extreme_settings_simulate_or_pause_with_a_message(controller):
    from armlab.lab.loop import LabLoop

    loop = LabLoop(controller=controller).start()
    try:
        paused = []
        for name, values in EXTREMES.items():
            loop.pop_events()
            before = loop.status().setting
            loop.set_params(values, controller)
            loop.set_speed(10.0)
            loop.play()
            # the status must be the new setting's: commands are queued, not applied at once
            ok = loop.wait_for(lambda s: s.setting > before and (s.snapshot.time > 0.3 or bool(s.paused_reason)), 20)
            s = loop.status()
            assert loop.alive, name
            assert ok, f"{name}: neither simulated nor paused"
            if s.paused_reason:  # paused: the user is told why
                paused.append(name)
                assert any(s.paused_reason in e.message for e in loop.pop_events()), name
            loop.reset()
        assert paused, "no extreme setting paused the arm: the check of the pause message never ran"
        before = loop.status().setting
        loop.set_params({})
        loop.play()
        assert loop.wait_for(lambda s: s.setting > before and s.playing and s.snapshot.time > 0.2
                             and not s.diverged, 20)
    finally:
        loop.stop()
    assert not loop.alive


BAD_UPLOADS = {
    "malformed.json": b'{"values": {"target_deg": 40,,}',
    "huge.json": json.dumps({"values": {"target_deg": 40.0}, "pad": "x" * (exchange.MAX_UPLOAD_BYTES + 10)}).encode(),
    "picture.json": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)),
    "list.json": b"[1, 2, 3]",
    "strings.json": b'{"target_deg": "40"}',
    "unknown.json": b'{"target_deg": 40, "warp_drive": 9}',
    "nan.json": b'{"target_deg": NaN}',
    "deep.json": b"[" * 100_00 + b"]" * 100_00,
    "empty.json": b"",
}


def test_bad_uploads_are_refused_and_the_setting_stays(pool, sandbox):
    tab, s = open_tab(pool, sandbox)
    before = dict(s.loop.status().values)
    for name, content in BAD_UPLOADS.items():
        pool.call(tab.upload("Upload parameters (JSON)", name, content))
        assert _until(lambda: f"{name} refused" in _titles(tab)), (name, tab.state.notifications)
    s.loop.flush()
    assert s.loop.status().values == before
    huge = dict(tab.state.notifications)["huge.json refused"]
    assert "64 KB" in huge
    pool.call(tab.upload("Upload parameters (JSON)", "good.json", b'{"target_deg": 50}'))
    assert s.loop.wait_for(lambda st: st.values["target_deg"] == 50.0, 10)
    assert _until(lambda: "good.json accepted" in _titles(tab))
    said = dict(tab.state.notifications)["good.json accepted"]
    assert "1 changed" in said and "target_deg 75 → 50" in said  # one notice, saying what changed


@pytest.fixture
def sandbox_here():
    """Sandbox arms stepped in this process: a controller patched in here exists only here."""
    app = LabApp(port=0, controller="epc", mode="sandbox", max_sessions=3, autoplay=False,
                 engine="group").start()
    yield app
    app.stop()


def test_a_failing_controller_pauses_only_its_session(pool, sandbox_here, monkeypatch):
    sandbox = sandbox_here
    monkeypatch.setitem(CONTROLLERS, "boom", _Boom)
    a, sa = open_tab(pool, sandbox)
    b, sb = open_tab(pool, sandbox)
    pool.call(b.click("Play"))
    sa.loop.set_controller("boom")
    pool.call(a.click("Play"))
    assert sa.loop.wait_for(lambda s: "deliberate classroom failure" in s.paused_reason, 10)
    assert not sa.loop.status().playing and sa.loop.alive
    assert _until(lambda: "Controller failed" in _titles(a))
    assert _until(lambda: any("Stopped" in m and "deliberate" in m for m in a.markdown()))
    t0 = sb.loop.status().snapshot.time
    assert sb.loop.wait_for(lambda s: s.playing and s.snapshot.time > t0 + 0.2, 10)
    assert "Controller failed" not in _titles(b)


def test_downloads_serve_only_the_asking_sessions_data(pool, sandbox):
    a, sa = open_tab(pool, sandbox)
    b, sb = open_tab(pool, sandbox)
    for tab, s, target in ((a, sa, 40.0), (b, sb, 110.0)):
        pool.call(tab.set_value(TARGET, target))
        assert s.loop.wait_for(lambda st: st.target_deg == target, 10)
        pool.call(tab.click("Run trial"))
    for s in (sa, sb):
        assert s.loop.wait_for(lambda st: st.whole_run and not st.trial_running, 60)
    pool.call(a.click("Download run (CSV)"))
    pool.call(a.click("Download parameters (JSON)"))
    def csv_name():
        return next((n for n in a.state.downloads if n.startswith("armlab-epc-") and n.endswith(".csv")), None)
    assert _until(lambda: csv_name() and "armlab-params.json" in a.state.downloads)
    assert json.loads(a.state.downloads["armlab-params.json"])["values"]["target_deg"] == 40.0
    text = a.state.downloads[csv_name()].decode()
    assert "# param target_deg = 40 deg\n" in text  # the file says which run it is
    csv_a = "".join(line for line in text.splitlines(keepends=True) if not line.startswith("# "))
    assert csv_a == exchange.run_csv(*sa.loop.run_table())
    assert csv_a != exchange.run_csv(*sb.loop.run_table())
    assert not b.state.downloads  # nothing was sent to the other tab
