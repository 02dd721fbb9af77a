from __future__ import annotations

import os

import pytest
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


@pytest.fixture(scope="session")
def forker(tmp_path_factory):
    """The interpreter that forks the crash tests' children (tests/forker.py), one per process."""
    from forker import Forker

    f = Forker(tmp_path_factory.mktemp("forker"))
    yield f
    f.close()
