"""The hypothesis profile tests/conftest.py loads: deterministic under CI, random in development."""

from __future__ import annotations

import os

from conftest import CI_MAX_EXAMPLES, ci_requested
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def test_ci_request_parsing():
    assert ci_requested({"CI": "true"}) and ci_requested({"CI": "1"}) and ci_requested({"CI": "yes"})
    assert not ci_requested({}) and not ci_requested({"CI": ""}) and not ci_requested({"CI": "false"})
    assert not ci_requested({"CI": "0"})


def test_loaded_profile_follows_ci():
    current = settings.default
    if ci_requested(os.environ):
        assert current.derandomize and current.database is None and current.max_examples == CI_MAX_EXAMPLES
    else:
        assert not current.derandomize
    assert current.deadline is None and current.print_blob
    assert HealthCheck.too_slow in current.suppress_health_check


def _run_property(profile: str) -> list[int]:
    """The examples one run of the same (always passing) property draws under ``profile``."""
    drawn: list[int] = []

    def prop(n: int) -> None:
        drawn.append(n)

    settings(settings.get_profile(profile), max_examples=8, database=None)(given(st.integers(-10**6, 10**6))(prop))()
    return drawn


def test_ci_profile_draws_the_same_examples_every_run():
    """Under the ci profile two runs of one property test the same examples (without a
    ``--hypothesis-seed`` the dev profile draws new ones each run)."""
    first, second = _run_property("ci"), _run_property("ci")
    assert first == second and len(set(first)) > 1
    assert not settings.get_profile("dev").derandomize
