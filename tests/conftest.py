from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

# CI machines have 2 cores and may be loaded: no per-example deadlines. The
# examples are derandomized, so a run is reproducible and CI is not flaky; the
# "explore" profile (HYPOTHESIS_PROFILE=explore) searches anew on every run.
settings.register_profile(
    "sysid",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
    derandomize=True,
)
settings.register_profile(
    "explore", deadline=None, suppress_health_check=[HealthCheck.too_slow], print_blob=True
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "sysid"))
