"""What a browser can reach: the bind address, the banner, and no path from input to disk or code."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from armlab.lab.app import LabApp

LAB = Path(__file__).resolve().parents[1] / "armlab" / "lab"
# Modules whose code runs on what a browser sends (callbacks, uploads, downloads).
FACING = ("gui.py", "exchange.py", "sweep_tab.py", "session.py", "app.py", "loop.py")
FORBIDDEN_CALLS = {"eval", "exec", "compile", "open", "__import__"}
FORBIDDEN_MODULES = {"pickle", "marshal", "shelve", "subprocess", "os", "shutil"}


def test_default_bind_is_this_machine_only():
    app = LabApp(port=0)
    try:
        assert app.server.get_host() == "127.0.0.1"
    finally:
        app.stop()


def test_a_wider_host_gets_a_warning_banner():
    proc = subprocess.Popen([sys.executable, "-m", "armlab.cli", "serve", "--host", "0.0.0.0", "--port", "0",
                             "--mode", "sandbox"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=LAB.parents[1])
    try:
        line = ""
        while "armlab lab:" not in line:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
        assert "sandbox" in line
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert "warning: listening on 0.0.0.0" in err


def test_browser_facing_code_has_no_path_to_files_or_code():
    for name in FACING:
        tree = ast.parse((LAB / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                assert node.func.id not in FORBIDDEN_CALLS, f"{name}:{node.lineno} calls {node.func.id}"
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                for m in mods:
                    assert m.split(".")[0] not in FORBIDDEN_MODULES, f"{name}:{node.lineno} imports {m}"
