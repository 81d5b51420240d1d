"""A one-minute soak of the sandbox lab (the ten-minute one is ``python -m armlab.harness.soak``).

Four stand-in tabs join and leave every few seconds while one of them changes a control every
second. Asserted: no traceback from the server, every session and loop freed once the tabs
have gone, no lab thread left running. Memory is reported, and only a runaway fails the test
(the 20 MB budget after warm-up is the long script's figure; one minute is too short to judge).
"""

from __future__ import annotations

import os

from armlab.harness.soak import format_soak, run_soak

SECONDS = float(os.environ.get("ARMLAB_SOAK_S", "60"))
RUNAWAY_MB = 100.0


def test_one_minute_soak_leaves_nothing_behind():
    r = run_soak(seconds=SECONDS, clients=4, mode="sandbox", warmup_s=SECONDS / 3)
    print(format_soak(r))
    assert r["tracebacks"] == 0, r["first_traceback"]
    assert r["tabs"]["opened"] > 4 and r["tabs"]["actions"] > 0
    assert r["drained"] and r["left_behind"] == {"sessions": 0, "group_loops": 0, "lab_threads": []}
    assert r["rss_growth_after_warmup_mb"] < RUNAWAY_MB
