"""The lab's background sweep: rows arrive, the best comes first, limits and cancel hold."""

import pytest

from armlab import params as P
from armlab.lab.sweep_runner import MAX_TRIALS, BackgroundSweep
from armlab.sweep import Axis


@pytest.fixture
def runner():
    r = BackgroundSweep()
    yield r
    r.close()


def test_sweep_runs_in_background_and_ranks_rows(runner):
    axes = [Axis("target_deg", (40.0, 60.0, 80.0)), Axis("antagonist_activation", (0.05, 0.2))]
    runner.start("epc-gsc", axes, P.resolve({}), 1.0)
    assert runner.state().running
    runner.join(120)
    s = runner.state()
    assert not s.running and s.error == "" and s.done == 6
    ranked = runner.ranked("steady_state_error_deg")
    errors = [abs(r[2 + 5]) for r in ranked]  # steady_state_error_deg is the 6th metric
    assert errors == sorted(errors)
    assert {(r[0], r[1]) for r in ranked} == {(t, a) for t in (40.0, 60.0, 80.0) for a in (0.05, 0.2)}


def test_limits_are_refused_with_a_message(runner):
    big = [Axis("target_deg", tuple(float(x) for x in range(MAX_TRIALS + 1)))]
    with pytest.raises(P.ParamError, match="more than the lab runs"):
        runner.start("epc", big, P.resolve({}), 1.0)
    with pytest.raises(P.ParamError, match="duration"):
        runner.start("epc", [Axis("target_deg", (30.0,))], P.resolve({}), 100.0)
    with pytest.raises(P.ParamError, match="unknown metric"):
        runner.ranked("nope")


def test_cancel_stops_the_sweep(runner):
    axes = [Axis("target_deg", tuple(float(x) for x in range(20, 120, 5)))]
    runner.start("epc-gsc", axes, P.resolve({}), 2.0)
    runner.cancel()
    runner.join(120)
    s = runner.state()
    assert not s.running and s.error == "cancelled" and s.done < 20
