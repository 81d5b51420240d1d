"""``armlab sweep``: grid, CSV rows equal to single trials, resume, a dying worker, Dask."""

import csv
import math

import pytest

from armlab import params as P
from armlab.cli import main
from armlab.metrics import trial_metrics
from armlab.sweep import KILL_ONCE_ENV, METRIC_COLUMNS, Axis, parse_grid, run_sweep
from armlab.trial import run_trial

DURATION = 1.0
# Points where FEPC's excitation is smooth: with velocity feedback (k_v > 0) the antagonist's
# excitation chatters near a = 0.01, which amplifies rounding and says nothing about the sweep.
AXES = [Axis("fepc.k_l", (0.5, 1.5)), Axis("target_deg", (60.0, 75.0, 90.0))]


def _rows(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def _value(text):
    if text == "":
        return None
    return {"True": True, "False": False}[text] if text in ("True", "False") else float(text)


def _by_point(rows, n=2):
    return {tuple(float(x) for x in r[:n]): r[n:] for r in rows}


@pytest.fixture(scope="module")
def base():
    return P.resolve({"fepc.k_v": 0.0})


def test_parse_grid_and_its_errors():
    axis = parse_grid("target_deg=30:90:4")
    assert axis.name == "target_deg" and axis.values == (30.0, 50.0, 70.0, 90.0)
    assert parse_grid("gsc.gate_mode=0:2:3").values == (0.0, 1.0, 2.0)  # a choice: every mode
    for bad, msg in [("target_deg=30:90", "expected NAME=START:STOP:N"),
                     ("nope=0:1:3", "unknown parameter 'nope'"),
                     ("target_deg=30:900:3", "outside the allowed range [0, 130]"),
                     ("target_deg=30:90:x", "N must be a whole number"),
                     ("gsc.gate_mode=0:2:5", "gsc.gate_mode=0.5 is not one of")]:
        with pytest.raises(P.ParamError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            parse_grid(bad)


def test_rows_match_single_trials_and_resume_runs_only_what_is_missing(tmp_path, base):
    out = tmp_path / "sweep.csv"
    first = run_sweep("fepc", AXES, base, DURATION, out, workers=2, progress=False)
    assert first["ran"] == 6
    header, rows = _rows(out)
    assert header == ["fepc.k_l", "target_deg"] + METRIC_COLUMNS
    got = _by_point(rows)
    assert len(got) == 6
    point = (1.5, 90.0)
    single = trial_metrics(run_trial(P.resolve(base, {"fepc.k_l": 1.5, "target_deg": 90.0}), "fepc", DURATION))
    for key, text in zip(METRIC_COLUMNS, got[point]):
        expect = single[key]
        if expect is None or isinstance(expect, bool):
            assert _value(text) == expect, key
        else:
            assert float(text) == pytest.approx(expect, abs=1e-9), key
    # lose two rows, as if interrupted; resume runs exactly those
    with open(out, "w", newline="") as fh:
        csv.writer(fh).writerows([header] + rows[:4])
    again = run_sweep("fepc", AXES, base, DURATION, out, workers=1, resume=True, progress=False)
    assert (again["ran"], again["skipped"]) == (2, 4)
    _, rows2 = _rows(out)
    assert _by_point(rows2) == got


def test_interrupted_sweep_keeps_finished_rows(tmp_path, base):
    out = tmp_path / "cut.csv"
    seen = []

    def interrupt(rows):
        seen.extend(rows)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep("epc", [Axis("target_deg", (40.0, 60.0, 80.0, 100.0))], base, 0.5, out,
                  workers=1, chunk=1, progress=False, on_rows=interrupt)
    _, rows = _rows(out)
    assert 1 <= len(rows) < 4 and len(seen) == 1
    done = run_sweep("epc", [Axis("target_deg", (40.0, 60.0, 80.0, 100.0))], base, 0.5, out,
                     workers=1, resume=True, progress=False)
    assert done["ran"] == 4 - len(rows)
    assert sorted(float(r[0]) for r in _rows(out)[1]) == [40.0, 60.0, 80.0, 100.0]


def test_a_worker_that_dies_loses_only_its_chunk(tmp_path, base, monkeypatch):
    marker = tmp_path / "killed-once"
    monkeypatch.setenv(KILL_ONCE_ENV, str(marker))
    out = tmp_path / "retry.csv"
    summary = run_sweep("constant", [Axis("constant.flexor", (0.2, 0.25, 0.3, 0.35))], base, 0.5, out,
                        workers=2, chunk=1, progress=False)
    assert marker.exists(), "the fault was not injected"
    assert summary["retries"] >= 1
    _, rows = _rows(out)
    assert sorted(float(r[0]) for r in rows) == [0.2, 0.25, 0.3, 0.35]


def test_dask_local_cluster_gives_the_same_rows(tmp_path, base):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        out = tmp_path / "dask.csv"
        run_sweep("fepc", AXES[:1], base, DURATION, out, dask_address=cluster.scheduler_address,
                  progress=False)
    local = tmp_path / "local.csv"
    run_sweep("fepc", AXES[:1], base, DURATION, local, workers=1, progress=False)
    assert _by_point(_rows(out)[1], 1) == _by_point(_rows(local)[1], 1)


def test_cli_sweep_writes_csv_and_heat_map(tmp_path, capsys):
    out = tmp_path / "cli.csv"
    code = main(["sweep", "--controller", "fepc", "--grid", "fepc.k_l=0.5:1.5:2", "--grid", "fepc.k_v=0:1:2",
                 "--duration", "0.5", "--out", str(out), "--workers", "1", "--plot", "final_angle_deg"])
    assert code == 0
    png = out.with_suffix(".final_angle_deg.png")
    assert png.exists() and png.stat().st_size > 5000
    assert len(_rows(out)[1]) == 4
    assert main(["sweep", "--controller", "fepc", "--grid", "fepc.k_l=0:1", "--duration", "1",
                 "--out", str(out)]) == 2
    assert "malformed --grid" in capsys.readouterr().err


def test_resume_refuses_a_different_setup(tmp_path, base):
    out = tmp_path / "s.csv"
    axes = [Axis("target_deg", (40.0, 60.0))]
    run_sweep("epc", axes, base, 0.3, out, workers=1, progress=False)
    for change in ({"controller": "constant"}, {"duration_s": 3.0},
                   {"base": P.resolve(base, {"friction_loss": 2.0})}):
        kw = {"controller": "epc", "duration_s": 0.3, "base": base, **change}
        with pytest.raises(P.ParamError, match="another setup"):
            run_sweep(kw["controller"], axes, kw["base"], kw["duration_s"], out, workers=1,
                      resume=True, progress=False)
    again = run_sweep("epc", axes, base, 0.3, out, workers=1, resume=True, progress=False)
    assert again["ran"] == 0 and again["skipped"] == 2


@pytest.mark.parametrize("argv, expect", [
    (["--duration", "-1"], "--duration must be a positive number"),
    (["--duration", "nan"], "--duration must be a positive number"),
    (["--duration", "1", "--workers", "-1"], "--workers must be 0"),
])
def test_cli_sweep_bad_arguments_fail_in_one_line(tmp_path, capsys, argv, expect):
    code = main(["sweep", "--controller", "epc", "--grid", "target_deg=40:60:2",
                 "--out", str(tmp_path / "x.csv"), *argv])
    assert code == 2
    err = capsys.readouterr().err
    assert expect in err and err.count("\n") == 1


def test_outputs_in_a_missing_folder_fail_before_running(tmp_path, capsys):
    missing = tmp_path / "nope" / "x.csv"
    assert main(["sweep", "--controller", "epc", "--grid", "target_deg=40:60:2", "--duration", "1",
                 "--out", str(missing)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["run", "--duration", "0.1", "--csv", str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and err.count("\n") == 1
