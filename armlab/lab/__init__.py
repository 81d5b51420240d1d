"""The browser lab: a simulation loop (no viser), a MuJoCo→viser scene, plots and controls.

``loop`` owns the simulation in one thread and is driven only by commands; ``scene``, ``plots``
and ``gui`` draw what its snapshots say; ``app`` wires them to a viser server.
"""
