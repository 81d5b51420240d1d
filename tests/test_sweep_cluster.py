"""Sweeps that never hang (issue 14, part 3): a real Dask scheduler and workers, each a process
started by the test on 127.0.0.1, killed mid-sweep; every wait bounded."""

import socket
import subprocess
import sys

import pytest

from armlab.cli import main

pytest.importorskip("distributed")

from dask_cluster import ROOT, DaskCluster, run_armlab, wait_for_rows  # noqa: E402


def _sweep(out, grid="target_deg=20:120:200", duration="3"):
    return ["sweep", "--controller", "epc", "--grid", grid, "--duration", duration, "--out", str(out)]


@pytest.fixture
def cluster(tmp_path):
    c = DaskCluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def _start_sweep(args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "armlab.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    return proc.returncode, out, err


def test_scheduler_dying_mid_sweep_exits_and_resume_finishes_it(cluster, tmp_path):
    cluster.add_worker()
    cluster.wait_for_workers(1)
    out = tmp_path / "s.csv"
    proc = _start_sweep([*_sweep(out), "--dask", cluster.address, "--connect-timeout", "5"])
    assert wait_for_rows(out, 1), "no rows came back"
    cluster.kill(cluster.scheduler)
    code, _, err = _finish(proc, timeout=60)  # within 60 s of the scheduler's death, or TimeoutExpired
    assert code not in (0, 2)
    assert "scheduler" in err and "went away" in err and "--resume" in err
    assert len(err.strip().splitlines()) == 1, err
    done, _ = run_armlab([*_sweep(out), "--resume", "--workers", "2"], timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(out.read_text().splitlines()) == 1 + 200


def test_a_port_where_no_scheduler_answers_fails_in_one_line(tmp_path):
    with socket.socket() as silent:  # accepts connections (the kernel's backlog) and never answers
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        port = silent.getsockname()[1]
        done, wall = run_armlab([*_sweep(tmp_path / "x.csv"), "--dask", f"tcp://127.0.0.1:{port}",
                                 "--connect-timeout", "3"], timeout=60)
    assert done.returncode == 2
    assert wall < 15
    assert done.stderr.strip().splitlines() == [done.stderr.strip()] and "no Dask scheduler answered" in done.stderr
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("address, says", [
    ("foo://127.0.0.1:8786", "unknown protocol 'foo://'"),
    ("tcp://no-such-host.invalid:8786", "unknown host 'no-such-host.invalid'"),
    ("tcp://127.0.0.1", "expected tcp://HOST:PORT"),
    ("tcp://127.0.0.1:1", "nothing listens there"),
])
def test_a_bad_dask_address_fails_in_one_line(address, says, tmp_path, capsys, monkeypatch):
    import armlab.cluster

    real = socket.getaddrinfo

    def no_dns(host, *a, **k):  # the test sends no query to a name server
        if host.endswith(".invalid"):
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return real(host, *a, **k)

    monkeypatch.setattr(armlab.cluster.socket, "getaddrinfo", no_dns)
    assert main([*_sweep(tmp_path / "x.csv"), "--dask", address]) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1, err


def test_no_worker_left_ends_the_sweep_after_the_worker_timeout(cluster, tmp_path):
    worker = cluster.add_worker()
    cluster.wait_for_workers(1)
    out = tmp_path / "w.csv"
    proc = _start_sweep([*_sweep(out), "--dask", cluster.address, "--worker-timeout", "3"])
    assert wait_for_rows(out, 1), "no rows came back"
    cluster.kill(worker)
    code, _, err = _finish(proc, timeout=60)
    assert code not in (0, 2)
    assert "no Dask worker left" in err and "--resume" in err


def test_a_lost_worker_is_reported_and_chunks_are_sized_by_the_cluster(cluster, tmp_path):
    cluster.add_worker(nthreads=2)
    doomed = cluster.add_worker(nthreads=1)
    cluster.wait_for_workers(2)
    out = tmp_path / "l.csv"
    proc = _start_sweep([*_sweep(out, "target_deg=20:120:240", "4"), "--dask", cluster.address])
    assert wait_for_rows(out, 1), "no rows came back"
    cluster.kill(doomed)
    code, printed, err = _finish(proc, timeout=240)
    assert code == 0, err
    assert len(out.read_text().splitlines()) == 1 + 240
    assert "on 3 Dask worker threads" in printed  # the cluster's count, not this machine's cores
    assert "1 workers lost" in printed
    again = int(printed.split(" chunks run again")[0].rsplit(" ", 1)[1])
    assert again >= 1, printed
