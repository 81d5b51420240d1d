"""The lab-stepping bench harness: it times a tree's LabLoop in a worker, and refuses a non-tree.

No timing assertions (shared, noisy machines): only that a figure comes back per tree and
controller, and bad input gets one line and exit code 2."""

from __future__ import annotations

import math

from armlab.harness import loop_bench


def test_it_times_each_tree_and_controller_in_a_worker():
    result = loop_bench.measure([loop_bench.THIS_TREE] * 2, ["epc-gsc"], steps=40, rounds=1,
                                sessions=2, turn=5)
    figures = result["us_per_step"]["epc-gsc"]
    assert len(figures) == 2 and all(math.isfinite(us) and us > 0 for us in figures)
    assert "[0]/[1]" in loop_bench.format_result(result)


def test_a_directory_that_is_no_armlab_tree_is_refused(tmp_path, capsys):
    assert loop_bench.main(["--against", str(tmp_path)]) == 2
    assert "not an armlab source tree" in capsys.readouterr().err
    assert loop_bench.main(["--sessions", "4"]) == 2
