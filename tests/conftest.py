"""Suite-wide settings: every property test is derandomised, so a run is reproducible."""

from __future__ import annotations

from hypothesis import settings

# No deadline: timing does not belong in tests, and a loaded 2-core CI machine misses 200 ms.
settings.register_profile("convoy", derandomize=True, print_blob=True, deadline=None)
settings.load_profile("convoy")
