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


def test_c2_c3_report_epc_and_epc_gsc_under_model_errors_and_c4_every_gate(out):
    _, rows = out
    for r in rows:
        if r.claim in ("C2", "C3"):
            for what in ("EPC+GSC", "EPC", "exact model", "kg unknown", "strength +", "within 0.5°"):
                assert what in r.numbers, (r.claim, r.preset, what)
        if r.claim == "C4":
            for gate in ("settle gate", "error-only gate", "ungated", "kg unknown"):
                assert gate in r.numbers, (r.preset, gate)


def test_the_c4_gates_are_the_gate_modes_they_are_named_after():
    """C4's runs differ in gsc.gate_mode only, one per mode, and the error-only gate leaves an
    unknown payload uncorrected where the settle gate does not (a short run is enough to see it)."""
    from armlab import params as P
    from armlab.reproduce import GATES, PAYLOAD_ERROR_KG, Reproduction

    assert sorted(GATES.values()) == sorted(P.GATE_MODES)
    rep = Reproduction(quick=True)
    row, panel = rep.c4("arm26")
    modes = {label: tr.values["gsc.gate_mode"] for label, tr in panel.runs.items() if label != "EPC"}
    assert modes == {label: float(P.GATE_MODES.index(m)) for label, m in GATES.items()}
    loaded = {m: rep.run("epc-gsc", rep.plant("arm26", **{"gsc.gate_mode": P.GATE_MODES.index(m),
                                                            "model_error.payload_kg": PAYLOAD_ERROR_KG}), 30.0)
              for m in ("settle", "error")}
    assert 75.0 - loaded["error"].final_angle_deg > 10.0 > 2.0 > abs(75.0 - loaded["settle"].final_angle_deg)


def test_convergence_table_holds_each_run_to_its_fine_step_limit():
    from armlab import params as P
    from armlab.reproduce import convergence_section, converged_runs
    from armlab.trial import run_trial

    runs = {"C1": [("less damped: friction 0", run_trial(P.resolve({"friction_loss": 0.0, "payload_kg": 0.5}), "epc", 1.0)),
                   ("arm26", run_trial(P.resolve({}), "epc", 1.0))]}
    checks = converged_runs(runs, scale=1 / 10)  # C1's 10 s cut to the 1 s these ran
    assert [r.label for r in checks["C1"]] == ["less damped: friction 0", "arm26"]
    assert all(r.fine_dt_ms == 0.05 and r.failures() == [] for r in checks["C1"])
    table = [ln for ln in convergence_section(checks) if ln.startswith("| C1 |")]
    assert len(table) == 2 and all(ln.endswith("| converged |") for ln in table)
