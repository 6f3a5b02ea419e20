"""The ``convoy`` command line: argument parsing and dispatch. The top layer: nothing imports it."""
