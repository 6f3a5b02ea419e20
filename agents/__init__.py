"""convoy's processes, in layers (each imports only the layers before it; tests/unit/test_layers.py
enforces it):

* ``core``: pure logic and control (estimator, controllers, followers, trajectories, metrics);
  no bus, clock or files.
* ``runtime``: what every process shares (bus session, signals, status, e-stop latch, flags,
  starting and stopping child processes).
* ``nodes``: the long-running processes (sim host, robot agents, serial driver, ground station).
* ``tools``: whole-convoy runs and orchestration (track, demo, launch, report).
* ``cli``: the ``convoy`` command; nothing imports it.
"""
