"""Suite-wide settings: every property test is derandomised, so a run is reproducible."""

from __future__ import annotations

from hypothesis import settings

settings.register_profile("convoy", derandomize=True, print_blob=True)
settings.load_profile("convoy")
