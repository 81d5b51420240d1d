"""``armlab sweep``: grid, CSV rows equal to single trials, resume, a dying worker, Dask."""

import csv
import math

import pytest

from armlab import params as P
from armlab.cli import main
from armlab.metrics import trial_metrics
from armlab.sweep import KILL_ONCE_ENV, METRIC_COLUMNS, RESULT_COLUMNS, Axis, parse_grid, run_sweep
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
    for bad, msg in [("target_deg=30:90", "expected NAME=START:STOP:N"),
                     ("nope=0:1:3", "unknown parameter 'nope'"),
                     ("target_deg=30:900:3", "outside the allowed range [0, 130]"),
                     ("target_deg=30:90:x", "N must be a whole number")]:
        with pytest.raises(P.ParamError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            parse_grid(bad)


def test_rows_match_single_trials_and_resume_runs_only_what_is_missing(tmp_path, base):
    out = tmp_path / "sweep.csv"
    first = run_sweep("fepc", AXES, base, DURATION, out, workers=2, progress=False)
    assert first["ran"] == 6
    header, rows = _rows(out)
    assert header == ["fepc.k_l", "target_deg"] + RESULT_COLUMNS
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


# --- issue 14, part 3: sweeps that never hang (the Dask cases are in test_sweep_cluster.py) -------
def test_grid_values_as_a_list_or_log_spaced():
    assert parse_grid("target_deg=40,75,110").values == (40.0, 75.0, 110.0)
    logs = parse_grid("gsc.large.kd=log:1e-8:1e-6:9").values
    assert len(logs) == 9 and logs[0] == 1e-8 and logs[-1] == 1e-6 and logs[4] == pytest.approx(1e-7)
    assert all(b / a == pytest.approx(logs[1] / logs[0]) for a, b in zip(logs, logs[1:]))
    for bad, msg in [("target_deg=40,900", "outside the allowed range"),
                     ("target_deg=40,40", "appears twice"),
                     ("gsc.large.kd=log:0:1e-6:3", "log spacing needs START and STOP above 0"),
                     ("target_deg=log:1:2", "expected NAME=START:STOP:N")]:
        with pytest.raises(P.ParamError, match=msg):
            parse_grid(bad)


def test_an_existing_out_is_refused_unless_resume_or_force(tmp_path, capsys):
    out = tmp_path / "o.csv"
    args = ["sweep", "--controller", "epc", "--grid", "target_deg=40,60", "--duration", "0.2",
            "--workers", "1", "--out", str(out)]
    assert main(args) == 0
    out.write_text(out.read_text() + "precious\n")
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--resume" in err and "--force" in err and err.count("\n") == 1
    assert "precious" in out.read_text()
    assert main([*args, "--force"]) == 0
    assert "precious" not in out.read_text() and len(_rows(out)[1]) == 2


def test_resume_repairs_a_cut_last_line_and_reruns_its_point(tmp_path, base):
    out = tmp_path / "cut.csv"
    axes = [Axis("target_deg", (40.0, 60.0, 80.0))]
    run_sweep("epc", axes, base, 0.3, out, workers=1, progress=False)
    whole = out.read_text()
    out.write_text(whole[: whole.rstrip("\n").rfind("\n") + 1] + whole.rstrip("\n").rsplit("\n", 1)[1][:9])  # kill -9
    again = run_sweep("epc", axes, base, 0.3, out, workers=1, resume=True, progress=False)
    assert (again["ran"], again["repaired_rows"]) == (1, 1)
    header, rows = _rows(out)
    assert all(len(r) == len(header) for r in rows)
    assert sorted(float(r[0]) for r in rows) == [40.0, 60.0, 80.0]


def test_a_failing_trial_is_a_row_with_its_message(monkeypatch, base):
    import armlab.batch_control
    from armlab.sweep import run_chunk

    real = armlab.batch_control.run_batch

    def fails_at_60(values, *a, **k):
        if any(v["target_deg"] == 60.0 for v in values):
            raise FloatingPointError("the muscle\nblew up")
        return real(values, *a, **k)

    monkeypatch.setattr(armlab.batch_control, "run_batch", fails_at_60)
    rows = run_chunk("epc", 0.3, base, ["target_deg"], [(40.0,), (60.0,), (80.0,)])
    by = {r[0]: r for r in rows}
    assert by[60.0][-1] == "FloatingPointError: the muscle blew up"
    assert all(x is None for x in by[60.0][1:-1])
    final = 1 + METRIC_COLUMNS.index("final_angle_deg")
    assert by[40.0][-1] == by[80.0][-1] == "" and by[40.0][final] is not None and by[60.0][final] is None


def test_too_big_a_grid_is_refused_before_anything_runs_with_an_estimate(tmp_path, capsys):
    out = tmp_path / "big.csv"
    grid = ["--grid", "target_deg=10:120:1000", "--grid", "payload_kg=0:1:200"]
    assert main(["sweep", "--controller", "epc", *grid, "--duration", "30", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "200000 trials is more than --max-trials 100000" in err and "about" in err and err.count("\n") == 1
    assert not out.exists()
    assert main(["sweep", "--controller", "epc", *grid, "--duration", "30", "--out", str(out), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("200000 trials: about ") and "measured" in printed and "more than --max-trials" in printed
    assert not out.exists()
