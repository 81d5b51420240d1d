"""The loop process (sandbox engine "process"): its arms are the lab's arms, bit for bit; its
commands are checked where they are given; its end is told, not silent.

No timing assertions: only what arrives and in what order.
"""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from armlab import params as P
from armlab.lab.loop import LabLoop, LabStatus
from armlab.lab.loop_host import LoopHost
from armlab.lab.record import RunRecord
from armlab.trial import run_trial


@pytest.fixture(scope="module")
def host():
    h = LoopHost()
    yield h
    h.stop()


def _trial_rows(loop, seconds: float) -> tuple[list[str], np.ndarray]:
    before = loop.status().run
    loop.run_trial(seconds)
    assert loop.wait_for(lambda s: s.run > before and s.whole_run and not s.trial_running, 120)
    assert loop.flush(30)
    return loop.record.table()


@pytest.mark.parametrize("controller", ["epc-gsc", "fepc"])
def test_an_arm_in_the_loop_process_is_the_lab_arm_row_by_row(host, controller):
    """A trial run in the loop process and mirrored here has the rows a LabLoop in this process
    records, and ``armlab run``'s, bit for bit (the PID acting, for the GSC family)."""
    values = P.resolve({"target_deg": 60.0, "initial_deg": 10.0, "model_error.payload_kg": 0.5})
    remote = host.new_loop(values, controller)
    try:
        columns, rows = _trial_rows(remote, 2.5)
        here = LabLoop(values, controller)
        here._trial(2.5)
        while here._trial_left:
            here._trial_chunk()
        here_columns, here_rows = here.record.table()
        assert columns == here_columns and rows.shape == here_rows.shape == (251, len(columns))
        assert np.array_equal(rows, here_rows, equal_nan=True)
        trial = run_trial(values, controller, 2.5, record_every=remote.record_every)
        keep = [columns.index(c) for c in trial.columns]
        assert np.array_equal(rows[:, keep], trial.data, equal_nan=True)
        # what the lab reads of it: metrics and one consistent copy of the run
        copy = remote.current_run()
        assert copy.controller == controller and np.array_equal(copy.rows, rows, equal_nan=True)
        assert here.step_metrics() is not None and repr(remote.step_metrics()) == repr(here.step_metrics())
    finally:
        remote.stop()


def test_commands_are_checked_here_and_applied_there_in_order(host):
    loop = host.new_loop(None, "epc")
    try:
        with pytest.raises(P.ParamError, match="speed"):
            loop.set_speed(1000)
        with pytest.raises(P.ParamError, match="unknown controller"):
            loop.set_controller("nope")
        with pytest.raises(P.ParamError, match="target_deg"):
            loop.set_param("target_deg", 1e9)
        with pytest.raises(P.ParamError):
            loop.drag(float("nan"))
        assert loop.set_param("target_deg", 40.0) == 40.0
        loop.set_speed(2.0)
        loop.set_controller("epc-gsc")  # a new run, with the target kept in the values
        loop.set_param("target_deg", 50.0)
        assert loop.flush(30)
        s = loop.status()
        assert isinstance(s, LabStatus)
        assert (s.values["target_deg"], s.speed, s.controller) == (50.0, 2.0, "epc-gsc")
        loop.play()
        assert loop.wait_for(lambda s: s.playing and s.snapshot.time > 0.3, 30)
        loop.pause()
        assert loop.flush(30) and not loop.status().playing
        t = loop.status().snapshot.time
        rows = loop.record.rows()
        assert rows[-1, 0] <= t and len(rows) == int(round(rows[-1, 0] / 0.01)) + 1  # every 10 ms row arrived
        assert np.all(np.diff(rows[:, 0]) > 0)
    finally:
        loop.stop()
    assert not loop.alive and len(host) == 0


def test_a_loop_that_cannot_be_made_fails_with_one_line(host, tmp_path):
    with pytest.raises(Exception) as err:
        host.new_loop(None, "epc", tmp_path / "missing.xml")
    assert "missing.xml" in str(err.value) and "\n" not in str(err.value)
    assert host.alive  # the process serves on


def test_the_end_of_the_loop_process_is_told_and_a_new_arm_starts_a_new_one():
    host = LoopHost()
    try:
        loop = host.new_loop(None, "epc")
        loop.play()
        assert loop.wait_for(lambda s: s.snapshot.time > 0.1, 30)
        os.kill(host.pid, signal.SIGKILL)
        assert loop.wait_for(lambda s: not s.playing and "simulation process ended" in s.paused_reason, 30)
        events = loop.pop_events()
        assert [e.title for e in events] == ["The simulation stopped"] and events[0].kind == "error"
        assert not loop.alive and not loop.flush(5)
        loop.play()  # told once already: a click on its page does nothing more
        assert not loop.status().playing and loop.pop_events() == []
        again = host.new_loop(None, "epc")  # the next tab gets an arm in a new process
        again.play()
        assert again.wait_for(lambda s: s.snapshot.time > 0.5, 30) and again.alive
        # the old process's end was told to its own arms only, never to the new process's
        assert again.status().playing and again.pop_events() == [] and len(host) == 1
    finally:
        host.stop()
    assert not host.alive


def test_what_cannot_be_sent_or_applied_fails_alone(host):
    """A value that cannot cross to the loop process, and a command that fails there in a way
    no check foresaw, are refused with a message; the process and the other arms run on."""
    witness = host.new_loop(None, "epc")
    try:
        witness.play()
        with pytest.raises(P.ParamError):
            host.new_loop({"target_deg": lambda: 1}, "epc")  # checked here: one line, nothing sent
        loop = host.new_loop(None, "epc")
        loop._call("set_speed")  # arrives without its argument: fails there, not with the process
        assert loop.flush(30) and witness.flush(30)
        events = loop.pop_events()
        assert [e.title for e in events] == ["Not applied"] and "TypeError" in events[0].message
        t = witness.status().snapshot.time
        assert witness.wait_for(lambda s: s.snapshot.time > t + 0.1, 30) and host.alive
        loop.stop()
    finally:
        witness.stop()


def test_a_mirrored_record_is_the_record():
    """``extend`` and ``newer_than`` (the mirror's path) give what row-by-row appends give,
    across the ring's wrap."""
    rng = np.random.default_rng(0)
    source, mirror = RunRecord(["a", "b"], capacity=50), RunRecord(["a", "b"], capacity=50)
    seen = 0
    for n in (3, 0, 20, 49, 1, 120, 7):
        for row in rng.normal(size=(n, 2)):
            source.append(list(row))
        mirror.extend(source.newer_than(seen))
        seen = source.appended
        assert len(mirror) == len(source)
        assert np.array_equal(mirror.rows(), source.rows())
