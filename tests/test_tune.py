"""``armlab tune``: bad input, the score, and properties of a real (tiny) tuning run: no worse
than the start, reproducible by ``armlab run``, deterministic per seed, within its budget."""

import csv
import json
import shlex

import pytest

from armlab import params as P
from armlab.cli import main
from armlab.lab.exchange import parse_params_json
from armlab.metrics import KEYS
from armlab.sweep import Axis
from armlab.tune import (Bound, Constraint, OBJECTIVES, TuneProblem, open_executor, optimise, plan,
                         parse_constraint, parse_scenario, parse_tune)

DURATION = 1.5
# FEPC from the defaults (k_l = k_v = 1) to two targets: a smooth response, cheap to run
TUNE = ["--controller", "fepc", "--tune", "fepc.k_l=0:4", "--tune", "fepc.k_v=0:3",
        "--scenario", "target_deg=40,110", "--duration", str(DURATION), "--workers", "1"]


def _problem(**kw) -> TuneProblem:
    args = dict(controller="fepc", bounds=(Bound("fepc.k_l", 0.0, 4.0), Bound("fepc.k_v", 0.0, 3.0)),
                base=P.resolve({}), scenarios=(Axis("target_deg", (40.0, 110.0)),), duration_s=DURATION,
                objective=OBJECTIVES["worst-itae"])
    args.update(kw)
    return TuneProblem(**args)


@pytest.mark.parametrize("bad, expect", [
    (["--tune", "nope=0:1"], "unknown parameter 'nope'"),
    (["--tune", "fepc.k_l=2:1"], "LO must be below HI"),
    (["--tune", "fepc.k_l=1:1"], "LO must be below HI"),
    (["--tune", "fepc.k_l=0:20"], "outside the allowed range"),
    (["--tune", "fepc.k_l=0-2"], "malformed --tune"),
    (["--tune", "gsc.large.kp=0:5"], "fepc does not read it"),
    (["--tune", "fepc.k_l=0:2", "--objective", "fastest"], "unknown objective 'fastest'"),
    (["--tune", "fepc.k_l=0:2", "--constraint", "wobble<=1"], "unknown metric 'wobble'"),
    (["--tune", "fepc.k_l=0:2", "--constraint", "overshoot_pct<5"], "malformed --constraint"),
    (["--tune", "fepc.k_l=0:2", "--constraint", "overshoot_pct<=x"], "malformed --constraint"),
    (["--tune", "fepc.k_l=0:2", "--scenario", "target_deg=40,,75"], "malformed --scenario"),
    (["--tune", "fepc.k_l=0:2", "--scenario", "target_deg=40,200"], "outside the allowed range"),
    (["--tune", "fepc.k_l=0:2", "--scenario", "fepc.k_l=1,2"], "more than once"),
    (["--tune", "fepc.k_l=0:2", "--budget", "9"], "--budget must be at least 10"),
    (["--tune", "fepc.k_l=0:2", "--workers", "2", "--dask", "tcp://127.0.0.1:1"], "not both"),
    ([], "at least one --tune"),
])
def test_bad_input_fails_with_one_line_and_exit_2(capsys, bad, expect):
    assert main(["tune", "--controller", "fepc", "--duration", "1", *bad]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("armlab: ")
    assert expect in err


def test_parsers_read_what_they_are_given():
    assert parse_tune("fepc.k_l=0.5:4") == Bound("fepc.k_l", 0.5, 4.0)
    assert parse_scenario("model_error.payload_kg=0,0.3") == Axis("model_error.payload_kg", (0.0, 0.3))
    assert parse_constraint("steady_state_error_deg<=0.3") == Constraint("steady_state_error_deg", 0.3)


def _metrics(**kw):
    m = {**dict.fromkeys(KEYS), "diverged": False}
    m.update(kw)
    return m


def test_score_aggregates_penalises_and_bounds_as_documented():
    p = _problem(constraints=(Constraint("overshoot_pct", 5.0), Constraint("steady_state_error_deg", 0.3),
                              Constraint("settling_time_s", 1.0)))
    bound = p.bound
    assert bound == pytest.approx(130.0 * DURATION**2 / 2)  # off by the joint range throughout
    ok = _metrics(itae_deg_s2=2.0, overshoot_pct=1.0, steady_state_error_deg=-0.2, settling_time_s=0.5)
    worse = _metrics(itae_deg_s2=6.0, overshoot_pct=1.0, steady_state_error_deg=0.1, settling_time_s=0.9)
    s = p.score([ok, worse])
    assert (s.objective, s.penalty, s.diverged) == (6.0, 0.0, 0)
    assert s.score == 6.0 + 1e-6 * 4.0  # the worst, ties broken by the mean
    assert _problem(objective=OBJECTIVES["itae"]).score([ok, worse]).objective == 4.0  # the mean
    # 2 % overshoot too much, an error of −0.5 deg (0.2 too much by magnitude), never settled
    # (counts as the duration, 0.5 s too late): penalty = bound × (2 + 0.2 + 0.5)
    bad = _metrics(itae_deg_s2=1.0, overshoot_pct=7.0, steady_state_error_deg=-0.5, settling_time_s=None)
    s = p.score([ok, bad])
    assert s.objective == 2.0 and s.penalty == pytest.approx(bound * 2.7)
    assert s.score == pytest.approx(s.objective + s.penalty, rel=1e-6)
    # equal worst scenarios: the better mean scores lower
    assert p.score([ok, worse]).score < p.score([worse, worse]).score
    # a diverged scenario: twice the bound, whatever its truncated metrics say
    s = p.score([ok, _metrics(itae_deg_s2=0.1, diverged=True)])
    assert s.objective == 2 * bound and s.diverged == 1 and s.penalty == 0.0
    # settling as the objective: a run that never settles scores the duration
    settle = _problem(objective=OBJECTIVES["worst-settling"])
    assert settle.score([_metrics(settling_time_s=None), _metrics(settling_time_s=0.4)]).objective == DURATION


def test_plan_never_exceeds_the_budget():
    for n in (1, 2, 4, 9):
        for budget in (10, 11, 17, 50, 99, 300, 1000, 4321):
            population, generations = plan(budget, n)
            assert population >= 5 and generations >= 1
            assert population * (generations + 1) <= budget
            assert population <= 15 * n or population == 5


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """One tiny tuning run through the CLI: (its JSON document, the --out folder)."""
    out = tmp_path_factory.mktemp("tune") / "result"
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["tune", *TUNE, "--budget", "15", "--seed", "3", "--json", "--out", str(out)]) == 0
    return json.loads(buf.getvalue()), out  # exactly one JSON document on stdout


def test_tuned_objective_is_no_worse_than_the_start_and_within_budget(tuned):
    doc, out = tuned
    assert doc["start_in_bounds"] and doc["start"] == {"fepc.k_l": 1.0, "fepc.k_v": 1.0}
    assert doc["after"]["objective"] <= doc["before"]["objective"]
    assert doc["trials"] <= doc["budget"] == 15
    for name, (lo, hi) in doc["tune"].items():
        assert lo <= doc["best"][name] <= hi
    with open(out / "history.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == doc["trials"]
    assert {float(r["fepc.k_l"]) for r in rows} >= {1.0}  # the start was a candidate
    best_row = min(rows, key=lambda r: float(r["score"]))
    assert {k: float(best_row[k]) for k in doc["best"]} == doc["best"]  # full precision in the CSV
    assert (out / "before_after.png").stat().st_size > 0
    assert json.loads((out / "tune.json").read_text())["best"] == doc["best"]


def test_armlab_run_reproduces_the_reported_metrics_exactly(tuned, capsys):
    doc, out = tuned
    assert len(doc["reproduce"]) == len(doc["after"]["scenarios"]) == 2
    for command, side in zip(doc["reproduce"], doc["after"]["scenarios"]):
        argv = shlex.split(command)
        assert argv[:2] == ["armlab", "run"]
        capsys.readouterr()
        assert main(argv[1:]) == 0
        ran = json.loads(capsys.readouterr().out)
        for key in (*KEYS, "diverged"):
            assert ran[key] == side["metrics"][key], key  # exact: same path, same floats
    # and the before side is armlab run with the start values (here the defaults)
    capsys.readouterr()
    assert main(["run", "--controller", "fepc", "--duration", str(DURATION), "--set", "target_deg=110", "--json"]) == 0
    ran = json.loads(capsys.readouterr().out)
    assert all(ran[k] == doc["before"]["scenarios"][1]["metrics"][k] for k in KEYS)


def test_parameter_file_uploads_to_the_tuned_setting(tuned):
    doc, out = tuned
    values, controller = parse_params_json((out / "params.json").read_text(), {"fepc"})
    assert controller == "fepc"
    assert values == P.resolve(doc["best"])  # every value, the tuned ones bit for bit


def test_same_seed_same_result_and_progress_and_budget():
    problem = _problem()
    seen = []
    a = optimise(problem, 12, seed=7, progress=lambda done, planned, best: seen.append((done, planned)))
    b = optimise(problem, 12, seed=7)
    c = optimise(problem, 12, seed=8)
    assert [r.values for r in a.history] == [r.values for r in b.history]
    assert [r.score for r in a.history] == [r.score for r in b.history]
    assert [r.values for r in a.history] != [r.values for r in c.history]
    assert len(a.history) <= 12 and a.history[0].values == problem.start
    assert a.best.score.score <= a.start.score.score
    dones = [d for d, _ in seen]
    assert dones == sorted(dones) and dones[-1] == len(a.history) and seen[-1][1] == a.planned


def test_cancel_stops_early_with_the_best_so_far():
    calls = []
    result = optimise(_problem(), 30, seed=1, cancel=lambda: len(calls) > 0,
                      progress=lambda *a: calls.append(a))
    assert result.stopped == "cancelled"
    assert 0 < len(result.history) < result.planned
    assert result.best.score.score == min(r.score.score for r in result.history)


def test_local_processes_score_as_this_process_does():
    problem = _problem(duration_s=0.5)
    here = optimise(problem, 10, seed=2, chunks=2)
    with open_executor(2) as (executor, chunks, _):
        assert chunks == 2
        there = optimise(problem, 10, seed=2, executor=executor, chunks=chunks)
    assert [r.score for r in here.history] == [r.score for r in there.history]


def test_a_dask_cluster_scores_as_this_process_does():
    distributed = pytest.importorskip("distributed")
    problem = _problem(duration_s=0.5)
    here = optimise(problem, 10, seed=2, chunks=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        with open_executor(dask_address=cluster.scheduler_address) as (executor, chunks, watch):
            assert chunks == 2  # one chunk per worker of the cluster
            there = optimise(problem, 10, seed=2, executor=executor, chunks=chunks, watch=watch)
    assert [r.score for r in here.history] == [r.score for r in there.history]


def test_a_trial_that_could_not_run_scores_as_diverged():
    from armlab.tune import _metrics

    cells = [None] * (len(KEYS) + 1) + ["RuntimeError: boom"]  # a sweep row with its error cell
    m = _metrics(cells)
    assert m["diverged"] is True and m["error"] == "RuntimeError: boom"
    assert _problem().score([m, m]).objective == 2 * _problem().bound


def test_progress_goes_to_stderr_only_when_asked(capsys):
    argv = ["tune", "--controller", "fepc", "--tune", "fepc.k_l=0:2", "--duration", "0.3",
            "--budget", "10", "--workers", "1", "--json"]
    assert main(argv) == 0
    quiet = capsys.readouterr()
    assert quiet.err == "" and json.loads(quiet.out)["trials"] == 10  # not a terminal: no bar
    assert main(argv + ["--progress"]) == 0
    drawn = capsys.readouterr()
    assert "10/10" in drawn.err and "trials" in drawn.err
    assert json.loads(drawn.out)["trials"] == 10  # stdout still holds one JSON document
