"""A class arriving at once, and a tab on a slow network (sandbox mode, stand-in tabs).

Properties, not speeds: every tab of a storm gets a working lab (controls, a scene frame and a
plot refresh arrive) and none is refused below ``max_sessions``; the arms already running drop no
simulated time and keep playing while thirty pages are built. The new arms arrive paused here,
so what is measured is the cost of arriving, not the machine's capacity for more playing arms
(that is ``armlab bench``). A tab that reads 4 KB/s, then nothing, has a bounded queue on the
server (what it cannot take is dropped, not queued), the others drop no simulated time, and once
it reads again it shows the arm's current state. The timings are printed, not asserted.

"Dropped no simulated time" is strict, and this 2-core machine is shared: other processes can
starve the simulation thread past its 0.25 s slack by themselves (seen at load average 15–20,
when even two arms alone dropped time). So a scenario that drops time is run once more (what the
arrivals or a slow tab cause would drop in both), and if the same sessions dropped time in the
control window too (no arrivals; the slow tab reading at full speed), the machine is too busy to
judge and the test says so and skips. Every other property is asserted in every attempt.
"""

from __future__ import annotations

import pytest

from armlab.harness.slowlink import CURRENT_S, format_slowlink, run_slowlink
from armlab.harness.storm import format_storm, run_storm
from armlab.lab.backlog import MAX_BACKLOG_BYTES

ROUND_KB = 256  # above the backlog bound: one pump round's drawing may still go out on top of it
ATTEMPTS = 2


def _until_clean(run, clean, control_clean):
    """``run()`` until ``clean(report)`` holds, at most ATTEMPTS times; the last report. Skips
    if the last attempt dropped time and so did its control window (the machine's own load)."""
    for _ in range(ATTEMPTS):
        r = run()
        if clean(r):
            return r
    if not control_clean(r):
        pytest.skip(f"the machine is too busy to judge real time: the control window dropped simulated "
                    f"time as well (load average {r['load_average_before']})")
    return r


def test_a_class_arriving_at_once_all_work_and_running_arms_drop_nothing():
    tabs, running = 30, 2

    def run():
        r = run_storm(tabs=tabs, within=5.0, running=running, arrivals_play=False, timeout=90.0)
        print(format_storm(r))
        assert r["max_sessions"] == tabs + running  # the storm fills the lab exactly: nobody over the limit
        assert r["working"] == tabs and r["never_working"] == 0, r["time_to_working_each_s"]
        assert r["refused"] == 0 and r["server_refused"] == 0
        assert r["sessions_at_end"] == tabs + running
        return r

    r = _until_clean(run, lambda r: not any(r["running_dropped_sim_s"]),
                     lambda r: not any(r["running_dropped_sim_s_after"]))
    assert r["running_kept_playing"]
    assert r["running_dropped_sim_s"] == [0.0] * running, r["running_dropped_sim_s"]


def test_a_slow_tab_is_dropped_for_not_queued_and_slows_nobody():
    bound_kb = MAX_BACKLOG_BYTES / 1024 + ROUND_KB

    def run():
        r = run_slowlink(witnesses=2, rate=4096.0, seconds=6.0)
        print(format_slowlink(r))
        for name in ("slow", "stalled"):  # every attempt: the queue is bounded
            p = r["phases"][name]
            assert p["max_queued_kb"] <= bound_kb, p
            assert p["max_queued_messages"] <= 200, p  # viser keeps the newest update per element
        return r

    r = _until_clean(run, lambda r: not any(any(p["others_dropped_sim_s"]) for p in r["phases"].values()),
                     lambda r: not any(r["phases"]["control"]["others_dropped_sim_s"]))
    slow, stalled, resumed = (r["phases"][p] for p in ("slow", "stalled", "resumed"))
    assert stalled["rounds_dropped_for_slow_tab"] > 0 and stalled["slow_tab_frames_per_s"] == 0
    for p in r["phases"].values():
        assert p["others_kept_playing"], p
        assert p["others_dropped_sim_s"] == [0.0, 0.0], p
    assert resumed["caught_up_s"] is not None, resumed  # current (within CURRENT_S) again
    assert resumed["slow_tab_behind_s"] <= CURRENT_S + 1.0 and resumed["slow_tab_frames_per_s"] > 0
    assert not r["slow_tab_disconnected"]
