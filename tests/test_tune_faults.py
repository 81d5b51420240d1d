"""``armlab tune`` that does not run to its end: Ctrl-C keeps the best so far and its files, a
Dask scheduler that dies ends it within bounded time in one line (a real scheduler and worker,
each a process started by the test on 127.0.0.1), and a budget too big is refused with an
estimate before anything runs."""

import csv
import json
import signal
import subprocess
import sys
import time

import pytest

from armlab.cli import main
from armlab.tune import plan
from dask_cluster import ROOT, DaskCluster
from waiting import until

# FEPC over three targets: cheap trials, a budget far larger than the test lets it finish
TUNE = ["tune", "--controller", "fepc", "--tune", "fepc.k_l=0:4", "--tune", "fepc.k_v=0:3",
        "--scenario", "target_deg=40,75,110", "--duration", "4", "--budget", "3000"]


def _trials_in(path) -> int:
    """Trials run so far, from the progress lines on stderr (a file: read while it is written)."""
    try:
        text = path.read_text()
    except OSError:
        return 0
    done = [int(line.split(":")[1].split("/")[0]) for line in text.splitlines() if line.startswith("tune: ")]
    return max(done, default=0)


@pytest.mark.parametrize("workers", ["1", "2"])  # in this process, and on local worker processes
def test_ctrl_c_keeps_the_best_so_far_and_writes_its_files(tmp_path, workers):
    out, log = tmp_path / "tuned", tmp_path / "err.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "armlab.cli", *TUNE, "--workers", workers, "--out", str(out),
                                 "--progress"], cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            # the first generation (30 candidates) is in once the progress line passes it
            assert until(lambda: _trials_in(log) > 30, 180), log.read_text()
            proc.send_signal(signal.SIGINT)
            printed, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    said = log.read_text()
    assert proc.returncode == 130, said
    assert "interrupted after" in said and "the best so far is above" in said
    assert "best so far" in printed and "fepc.k_l" in printed and "fepc.k_v" in printed
    doc = json.loads((out / "tune.json").read_text())
    assert doc["interrupted"] and doc["stopped"] == "interrupted" and 30 <= doc["trials"] < doc["planned"]
    with open(out / "history.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == doc["trials"]
    best = min(rows, key=lambda r: float(r["score"]))
    assert {k: float(best[k]) for k in doc["best"]} == doc["best"]
    assert repr(doc["best"]["fepc.k_l"]) in printed  # the printed best is the one kept
    assert doc["best_searched"]["score"] <= doc["start_searched"]["score"]
    assert json.loads((out / "params.json").read_text())["values"]["fepc.k_l"] == doc["best"]["fepc.k_l"]


def test_a_budget_above_the_maximum_is_refused_with_an_estimate(capsys):
    assert main([*TUNE, "--max-trials", "1000"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--budget 3000 is more than --max-trials 1000" in err
    assert "measured" in err and "local workers" in err


def test_dry_run_prints_the_trials_and_an_estimate_and_runs_nothing(capsys, tmp_path):
    out = tmp_path / "none"
    assert main([*TUNE, "--dry-run", "--workers", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    population, generations = plan(3000, 2)
    assert printed.startswith(f"{population * (generations + 1)} trials (") and "of 3 scenario(s)" in printed and "on 2 local workers" in printed
    assert not out.exists()


@pytest.fixture
def cluster(tmp_path):
    pytest.importorskip("distributed")
    c = DaskCluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def test_scheduler_dying_mid_tune_exits_in_one_line_within_60_s(cluster, tmp_path):
    cluster.add_worker(nthreads=2)
    cluster.wait_for_workers(1)
    out, log = tmp_path / "tuned", tmp_path / "err.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "armlab.cli", *TUNE, "--dask", cluster.address,
                                 "--connect-timeout", "5", "--out", str(out), "--progress"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            assert until(lambda: _trials_in(log) > 30, 180), log.read_text()
            cluster.kill(cluster.scheduler)
            t0 = time.monotonic()
            printed, _ = proc.communicate(timeout=60)  # within 60 s of its death, or TimeoutExpired
            wall = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
    said = [line for line in log.read_text().splitlines() if not line.startswith("tune: ")]
    assert proc.returncode == 1, said
    assert len(said) == 1 and said[0].startswith("armlab: tune stopped:") and "went away" in said[0], said
    assert "best of" in said[0] and str(out) in said[0]
    doc = json.loads((out / "tune.json").read_text())
    assert doc["stopped"] == "cluster lost" and doc["trials"] >= 30
    print(f"\nexited {wall:.1f} s after the scheduler's death")
