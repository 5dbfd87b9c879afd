"""Shared fixtures: the shipped default vehicle file, its vehicle and its inner-loop parameters."""

from __future__ import annotations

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
