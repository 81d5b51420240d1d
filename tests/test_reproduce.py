"""`armlab reproduce` on its shortened setting: a row per claim, a figure and traces per claim."""

import csv
import re

import pytest

from armlab.cli import main
from armlab.reproduce import FAILS, HOLDS, PARTLY, reproduce

CLAIMS = [f"C{i}" for i in range(1, 9)]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = tmp_path_factory.mktemp("reproduction")
    rows = reproduce(d, quick=True)
    return d, rows


def table_rows(report: str) -> list[list[str]]:
    """Cells of the report's claim table, split on unescaped pipes."""
    rows = []
    for line in report.splitlines():
        if re.match(r"^\| C\d ", line):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
            rows.append(cells)
    return rows


def test_report_has_a_row_per_claim_with_a_verdict(out):
    d, rows = out
    table = table_rows((d / "report.md").read_text())
    assert len(table) == len(rows)
    assert sorted({r[0] for r in table}) == CLAIMS
    for cells in table:
        assert len(cells) == 5, cells  # claim, preset, measured, verdict, why
        assert cells[3] in (HOLDS, PARTLY, FAILS)
        assert re.search(r"\d", cells[2]), "a row without a measured number"
        assert cells[4]


def test_each_plant_claim_runs_under_arm26_and_its_preset(out):
    _, rows = out
    expected = {"C1": "fig6", "C2": "fig7", "C3": "fig7", "C4": "fig8", "C5": "fig9", "C6": "fig11", "C7": "fig12"}
    for claim, preset in expected.items():
        presets = [r.preset for r in rows if r.claim == claim]
        assert "arm26" in presets and preset in presets, (claim, presets)


def test_figure_and_traces_per_claim(out):
    d, _ = out
    for claim in CLAIMS:
        png = d / f"{claim}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        with open(d / f"{claim}.csv") as fh:
            reader = csv.reader(fh)
            header = next(reader)
            first = next(reader)
        assert len(first) == len(header)
    with open(d / "C1.csv") as fh:
        presets = {row["preset"] for row in csv.DictReader(fh)}
    assert presets == {"arm26", "fig6"}


def test_cli_registers_reproduce(tmp_path, capsys):
    assert main(["reproduce", "--quick", "--no-figures", "--out", str(tmp_path), "--progress"]) == 0
    printed, err = capsys.readouterr()
    assert all(c in printed for c in CLAIMS)
    assert f"reproduce: {len(CLAIMS)}/{len(CLAIMS)} claims" in err  # --progress draws off a terminal too
    assert (tmp_path / "report.md").exists() and not (tmp_path / "C1.png").exists()
