"""Suite-wide settings and fixtures: every property test is derandomised, so a run is
reproducible; ``fake_clock`` and ``processes`` (defined in helpers.py) serve every tier."""

from __future__ import annotations

from helpers import fake_clock, processes
from hypothesis import settings

__all__ = ["fake_clock", "processes"]

# No deadline: timing does not belong in tests, and a loaded 2-core CI machine misses 200 ms.
settings.register_profile("convoy", derandomize=True, print_blob=True, deadline=None)
settings.load_profile("convoy")
