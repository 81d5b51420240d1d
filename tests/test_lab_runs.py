"""Kept runs: named by controller and differences, coloured apart, at most six, CSVs that say
what they are."""

import io

import numpy as np
import pytest

from armlab import params as P
from armlab.lab.runs import MAX_KEPT, RunShelf, csv_name, run_name
from armlab.presets import PRESETS
from armlab.trial import write_table


def _rows(n=5):
    return ["time", "angle", "lab.target_deg"], np.column_stack([np.arange(n) * 0.01, np.zeros(n), np.ones(n)])


def test_names_say_controller_preset_and_what_else_differs():
    assert run_name(P.resolve({}), "epc") == "epc · defaults"
    assert run_name(P.resolve({"friction_loss": 0.0}), "epc") == "epc · friction_loss=0"
    # a gain the controller does not read does not name its run
    assert run_name(P.resolve({"fepc.k_v": 3.0}), "epc") == "epc · defaults"
    assert run_name(P.resolve({**PRESETS["fig11"].values}), "fepc") == "fepc · fig11"
    assert run_name(P.resolve({**PRESETS["fig11"].values, "target_deg": 40.0}), "fepc") == "fepc · fig11, target_deg=40"


def test_shelf_keeps_six_in_distinct_colours_and_refuses_the_seventh():
    shelf = RunShelf()
    columns, rows = _rows()
    kept = [shelf.keep(columns, rows, "epc", P.resolve({})) for _ in range(MAX_KEPT)]
    assert len({r.colour for r in kept}) == MAX_KEPT
    with pytest.raises(P.ParamError, match="remove one"):
        shelf.keep(columns, rows, "epc", P.resolve({}))
    with pytest.raises(P.ParamError, match="no data"):
        RunShelf().keep(columns, rows[:1], "epc", P.resolve({}))
    v = shelf.version
    shelf.rename(kept[0].key, "  my   run ")
    shelf.show(kept[1].key, False)
    shelf.remove(kept[2].key)
    runs = shelf.runs()
    assert shelf.version == v + 3 and len(runs) == MAX_KEPT - 1
    assert runs[0].name == "my run" and not runs[1].visible
    again = shelf.keep(columns, rows, "fepc", P.resolve({}))
    assert again.colour == kept[2].colour  # the freed colour is reused


def test_kept_csv_begins_with_what_the_run_is():
    columns, rows = _rows()
    run = RunShelf().keep(columns, rows, "epc", P.resolve({"target_deg": 40.0}),
                          metrics={"settling_time_s": None, "overshoot_pct": 1.5})
    text = run.csv()
    lines = text.splitlines()
    assert lines[0] == "# armlab run: epc · target_deg=40" and lines[1] == "# controller: epc"
    assert "# param target_deg = 40 deg" in lines and "# metric settling_time_s = none" in lines
    body = [line for line in lines if not line.startswith("#")]
    out = io.StringIO()
    write_table(out, ["time", "angle"], rows[:, :2])  # lab.* columns left out, as armlab run --csv
    assert body == out.getvalue().splitlines()
    assert csv_name("epc", 0.0).startswith("armlab-epc-") and csv_name("epc", 0.0).endswith(".csv")
