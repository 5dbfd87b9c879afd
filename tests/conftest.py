"""Shared fixtures: the shipped default vehicle file, its vehicle and its inner-loop parameters.

Under CI=true (.ci/run) a skip is a failure. CI installs every extra the tests use
(``.[test,campaign,fast]`` and MAVProxy) on Linux, which has /dev/full and CPU affinity, so no
skip condition in tests/ holds there: a skip on CI means the install or the machine is broken,
and it must not pass as green. Elsewhere the skips stay skips.
"""

from __future__ import annotations

import os
from collections.abc import Generator
from typing import Any

import pytest

import quadmodel
from quadmodel import InnerLoopParams, VehicleFile, VehicleParams


@pytest.fixture(scope="session")
def vehicle_file() -> VehicleFile:
    """quadmodel.default_vehicle(): the shipped default.toml (frozen, so shared safely)."""
    return quadmodel.default_vehicle()


@pytest.fixture(scope="session")
def vehicle(vehicle_file: VehicleFile) -> VehicleParams:
    return vehicle_file.vehicle


@pytest.fixture(scope="session")
def inner_loop(vehicle_file: VehicleFile) -> InnerLoopParams:
    return vehicle_file.inner_loop


# -- CI: a skip is a failure ------------------------------------------------------------------

ON_CI = os.environ.get("CI") == "true"


def _ci_failure(reason: str) -> str:
    return (f"skipped under CI=true ({reason}): on CI a skip is an install bug; .ci/run installs "
            "every dependency the tests use (docs/dependencies.md)")


def _skip_reason(longrepr: Any) -> str:
    if isinstance(longrepr, tuple) and len(longrepr) == 3:  # (path, line, "Skipped: why")
        return str(longrepr[2])
    return str(longrepr)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]
                              ) -> Generator[None, Any, None]:
    """A test skipped (skip, skipif, importorskip) fails under CI=true; xfail is left alone."""
    outcome = yield
    report = outcome.get_result()
    if ON_CI and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = _ci_failure(_skip_reason(report.longrepr))


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Generator[None, Any, None]:
    """A module skipped at import (pytest.skip(allow_module_level=True), importorskip) is a
    collection error under CI=true."""
    outcome = yield
    report = outcome.get_result()
    if ON_CI and report.skipped:
        report.outcome = "failed"
        report.longrepr = _ci_failure(_skip_reason(report.longrepr))
