"""The serving bench harness: every phase draws, the tabs receive it, and a non-tree is refused.

No timing assertions (shared, noisy machines): only that each phase comes back with what it
drew and what the tabs received, and bad input gets one line and exit code 2."""

from __future__ import annotations

import math

from armlab.harness import serve_bench


def test_each_phase_draws_what_it_names_and_the_tabs_receive_it():
    result = serve_bench.measure([serve_bench.THIS_TREE], sessions=2, seconds=1.0, rounds=1)
    ph = {k: v[0] for k, v in result["phases"].items()}
    assert set(ph) == set(serve_bench.PHASES)
    assert ph["scene"]["frames_per_session_s"] > 0 and ph["scene"]["plot_updates_per_session_s"] == 0
    assert ph["plots"]["plot_updates_per_session_s"] > 0 and ph["plots"]["frames_per_session_s"] == 0
    assert ph["text"]["text_updates_per_session_s"] > 0
    assert ph["app"]["frames_per_session_s"] > 0 and ph["app"]["plot_updates_per_session_s"] > 0
    assert ph["scene"]["tab_frames_per_s"]["min"] > 0 and ph["plots"]["tab_plots_per_s"]["min"] > 0
    for k in ("scene", "plots", "text"):
        assert all(math.isfinite(ph[k][f"{t}_ms_per_item"]) and ph[k][f"{t}_ms_per_item"] > 0
                   for t in ("pump", "viser")), k
    assert serve_bench.projected_cores(result, 0) > 0
    assert "projected" in serve_bench.format_result(result)


def test_a_directory_that_is_no_armlab_tree_is_refused(tmp_path, capsys):
    assert serve_bench.main(["--against", str(tmp_path)]) == 2
    assert "not an armlab source tree" in capsys.readouterr().err
    assert serve_bench.main(["--sessions", "0"]) == 2
