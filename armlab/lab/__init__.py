"""The browser lab: a simulation loop (no viser), a MuJoCo→viser scene, plots and controls.

``loop`` owns the simulation in one thread and is driven only by commands; ``scene``, ``plots``
and ``gui`` draw what its snapshots say; ``app`` wires them to a viser server.
"""

# sandbox mode: where the arms run — every loop in the loop process (the lab's process then only
# draws: two cores, not one), all on one thread of the lab's process (cheaper than threads), or a
# thread each. Here, not in app.py, so the CLIs list them without importing viser.
ENGINES = ("process", "group", "threads")
