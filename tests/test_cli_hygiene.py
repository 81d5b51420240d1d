"""What a command-line user trips over (issue 15): --json that pipes, ports that say what they
do, one quiet-unless-asked progress style, and lab tests that print nothing when they pass."""

import io
import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from armlab.cli import main
from armlab.progress import progress_bar

ROOT = Path(__file__).resolve().parents[1]
QUICK_BENCH = ["--steps", "200", "--rounds", "1"]


def _armlab(*args, timeout=180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "armlab.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


# --- every --json prints exactly one JSON document on stdout --------------------------------------
@pytest.mark.parametrize("args", [
    ["run", "--duration", "0.2", "--json"],
    ["bench", "--json", *QUICK_BENCH],
    ["bench", "--batch", "1", "--json", *QUICK_BENCH],
    ["bench", "--lab", "--seconds", "0.3", "--json", *QUICK_BENCH],  # a lab and a browser in-process
    ["bench", "--clients", "2", "--seconds", "1", "--json"],
], ids=["run", "bench", "bench-batch", "bench-lab", "bench-clients"])
def test_json_output_is_one_document_on_stdout(args):
    done = _armlab(*args)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)  # one document, nothing before or after it
    assert isinstance(doc, dict) and doc


def test_the_lab_prints_nothing_on_stdout(capfd):
    from armlab.lab.app import LabApp

    LabApp(port=0).start().stop()
    out, err = capfd.readouterr()
    assert out == ""
    assert "viser" in err  # its banner is a log line, on stderr


def test_json_mode_sends_a_commands_stray_prints_to_stderr(capsys, monkeypatch):
    import armlab.trial

    real = armlab.trial.run_trial

    def chatty(*a, **k):
        print("a library's banner")
        return real(*a, **k)

    monkeypatch.setattr(armlab.trial, "run_trial", chatty)
    assert main(["run", "--duration", "0.1", "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["controller"] == "constant"
    assert "a library's banner" in err


# --- ports ---------------------------------------------------------------------------------------------
@pytest.fixture
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_an_explicit_busy_port_fails_with_one_line(busy_port):
    done = _armlab("serve", "--port", str(busy_port), timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"armlab: port {busy_port} is in use; choose another or --port 0 for any free one"]
    assert done.stdout == ""


def test_the_default_port_when_busy_moves_on_with_a_warning(busy_port, monkeypatch, capsys):
    from armlab.lab import cli as lab_cli

    served = []
    monkeypatch.setattr(lab_cli, "DEFAULT_PORT", busy_port)
    monkeypatch.setattr(lab_cli, "serve_until_stopped", lambda app: (served.append(app.port), app.stop()))
    assert main(["serve"]) == 0
    assert served and served[0] != busy_port
    err = capsys.readouterr().err
    assert f"armlab: warning: port {busy_port} is in use; serving on {served[0]} instead" in err


# --- progress ----------------------------------------------------------------------------------------------
class Terminal(io.StringIO):
    def isatty(self):
        return True


@pytest.mark.parametrize("enabled, stream, drawn", [
    (None, io.StringIO(), False),  # not a terminal: quiet
    (True, io.StringIO(), True),  # --progress: plain lines
    (None, Terminal(), True),  # a terminal: rich's bar
    (False, Terminal(), False),
], ids=["pipe", "pipe+progress", "terminal", "off"])
def test_progress_is_quiet_off_a_terminal_unless_asked(enabled, stream, drawn):
    with progress_bar(5, "sweep", enabled, done=2, stream=stream) as advance:
        advance(2)
        advance(1)
    text = stream.getvalue()
    if not drawn:
        assert text == ""
        return
    assert "5/5" in text and "trials" in text and "/s" in text


def test_plain_progress_says_rate_and_time_left():
    stream = io.StringIO()
    with progress_bar(10, "sweep", True, stream=stream) as advance:
        advance(4)  # the first advance shows at once
    first = stream.getvalue().splitlines()[0]
    assert first.startswith("sweep: 4/10 trials") and "s left" in first


def test_sweep_progress_follows_the_flag(tmp_path, capsys):
    common = ["sweep", "--controller", "epc", "--grid", "target_deg=40:80:3", "--duration", "0.2", "--workers", "1"]
    assert main([*common, "--out", str(tmp_path / "a.csv")]) == 0
    assert "trials" not in capsys.readouterr().err.replace("3 trials run", "")
    assert main([*common, "--out", str(tmp_path / "b.csv"), "--progress"]) == 0
    assert "sweep: 3/3 trials" in capsys.readouterr().err


# --- quiet tests -----------------------------------------------------------------------------------------
QUIET_LAB_TEST = '''
from armlab.lab.app import LabApp  # imported at collection, as the lab's tests do


def test_a_lab_whose_page_outlives_it():
    app = LabApp(port=0).start()
    app.stop()
    app.server.scene.add_frame("/late")  # a message after the server stopped: viser warns
'''


def test_a_passing_lab_test_prints_nothing_but_its_result(tmp_path):
    (tmp_path / "test_quiet_lab.py").write_text(QUIET_LAB_TEST)
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c",
                           str(ROOT / "pyproject.toml"), "--rootdir", str(ROOT), str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout
    lines = [line for line in done.stdout.splitlines() if line.strip()]
    assert len(lines) == 2 and lines[-1].startswith("1 passed"), done.stdout  # the dot line and the count
