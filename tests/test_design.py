"""LQR/LQI design (Eqs. 23-33) and the heading schedules (Eq. 25 and the continuous gain)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.design import (C_TRACKED, MODEL_KINDS, Design, DesignModel, Weights,
                             heading_rotation)
from offboard.schedule import (N_DISCRETE, SECTOR_RAD, DiscreteSchedule, RotationSchedule,
                               TableSchedule, make_schedule, max_rel_error_vs_care)
from quadmodel import InnerLoopParams, VehicleParams
from quadmodel import state as S
from quadmodel.frames import wrap_pi

SIGMA_X, SIGMA_Y, SIGMA_Z, SIGMA_PSI = range(12, 16)


def design(vehicle: VehicleParams, inner: InnerLoopParams, kind: str = "paper",
           integral: bool = True, weights: Weights | None = None) -> Design:
    return Design(DesignModel(kind, vehicle, inner), weights or Weights(),  # type: ignore[arg-type]
                  integral=integral)


@pytest.fixture(scope="module")
def lqi(vehicle_file: object) -> Design:
    return design(vehicle_file.vehicle, vehicle_file.inner_loop)  # type: ignore[attr-defined]


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


# --- gain structure --------------------------------------------------------------------------


def test_lqi_gain_shape_and_integral_block(lqi: Design) -> None:
    k = lqi.gain(0.0)
    assert k.shape == (4, 16)
    k2 = k[:, 12:]
    # psi = 0: x is driven by pitch (u3), y by roll (u2), z by thrust (u1), psi by yaw (u4)
    expected = np.zeros((4, 4))
    expected[2, 0] = 1.0  # sqrt(1e-3 / 1e-3); x behind -> sigma_x < 0 -> u3 > 0 -> nose down
    expected[1, 1] = -1.0  # y behind -> sigma_y < 0 -> u2 < 0 -> roll left (vy' = -g phi)
    expected[0, 2] = 10.0  # sqrt(0.1 / 1e-3)
    expected[3, 3] = 10.0
    np.testing.assert_allclose(k2, expected, atol=1e-6)


def test_integral_gain_sign_convention(lqi: Design) -> None:
    """python-control integrates +C x (sigma' = C x - r, Eq. 27): K2 for sigma_z on u1 is > 0,
    so a vehicle below its reference (sigma_z < 0) gets more thrust from u = -K2 sigma."""
    k = lqi.gain(1.3)
    assert k[0, SIGMA_Z] > 0
    assert k[3, SIGMA_PSI] > 0
    assert k[0, S.Z] > 0 and k[3, S.PSI] > 0  # same sign as the proportional part


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.4, 5.0])
def test_integral_columns_obey_the_riccati_identity(lqi: Design, psi: float) -> None:
    """The sigma columns of A_aug are zero, so the ARE's (sigma, sigma) entry gives
    sum_j R_j K_j,sigma^2 = Q_sigma exactly: |K2| = sqrt(Q_sigma / R) for the paper's R = r I."""
    k = lqi.gain(psi)
    w = lqi.weights
    r = np.asarray(w.r_diag)
    np.testing.assert_allclose((r[:, None] * k[:, 12:] ** 2).sum(axis=0), w.q_sigma_diag,
                               rtol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(k[:, 12:], axis=0), [1, 1, 10, 10], rtol=1e-8)


def test_lqr_gain_shape_and_position_gain(vehicle: VehicleParams, inner_loop: InnerLoopParams) -> None:
    d = design(vehicle, inner_loop, integral=False)
    k = d.gain(0.4)
    assert k.shape == (4, 12)
    assert d.n_aug == 12
    # the position columns of A are zero: |K_z| = sqrt(Q_z / R) = 100
    assert k[0, S.Z] == pytest.approx(100.0, rel=1e-8)
    np.testing.assert_allclose(np.linalg.norm(k[:, [S.X, S.Y]], axis=0), [100, 100], rtol=1e-8)


def test_lqi_differs_from_lqr(vehicle: VehicleParams, inner_loop: InnerLoopParams) -> None:
    k_lqr = design(vehicle, inner_loop, integral=False).gain(0.0)
    k_lqi = design(vehicle, inner_loop, integral=True).gain(0.0)
    assert not np.allclose(k_lqi[:, :12], k_lqr)


def test_weights_defaults_are_the_papers() -> None:
    w = Weights()
    np.testing.assert_array_equal(np.diag(w.q), [10, 10, 10, 1, 1, 1, 1, 1, 10, 1, 1, 1])
    np.testing.assert_array_equal(np.diag(w.r), [1e-3] * 4)
    assert w.q_aug.shape == (16, 16)
    np.testing.assert_array_equal(np.diag(w.q_aug)[12:], [1e-3, 1e-3, 0.1, 0.1])
    assert w.xy_symmetric


# --- closed-loop stability -------------------------------------------------------------------

BOUNDARIES = SECTOR_RAD * np.arange(N_DISCRETE)
CHECK_HEADINGS = np.concatenate([BOUNDARIES, BOUNDARIES - 1e-9, BOUNDARIES + SECTOR_RAD / 2,
                                 BOUNDARIES + SECTOR_RAD / 4])


def max_real(d: Design, psi: float, k: np.ndarray) -> float:
    return float(np.linalg.eigvals(d.closed_loop(psi, k)).real.max())


@pytest.mark.parametrize("integral", [False, True], ids=["lqr", "lqi"])
@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_closed_loop_stable_everywhere(vehicle: VehicleParams, inner_loop: InnerLoopParams,
                                       kind: str, integral: bool) -> None:
    d = design(vehicle, inner_loop, kind, integral)
    disc = DiscreteSchedule(d)
    n = d.n_aug
    # at the 12 design points with their own gain
    for k, psi in enumerate(disc.points_rad):
        assert disc.sector(psi) == k
        assert max_real(d, float(psi), disc.gains[k]) < -1e-3
        assert d.closed_loop(float(psi), disc.gains[k]).shape == (n, n)
    # at boundaries and midpoints with the discrete gain (up to 15 degrees off)
    worst_mismatch = 0.0
    for psi in CHECK_HEADINGS:
        k = disc.sector(float(psi))
        mismatch = abs(float(wrap_pi(float(psi) - disc.points_rad[k])))
        worst_mismatch = max(worst_mismatch, mismatch)
        assert max_real(d, float(psi), disc.gain(float(psi))) < -1e-3, psi
    assert worst_mismatch == pytest.approx(math.radians(15), abs=1e-6)
    # with the continuous schedule at random headings
    cont = make_schedule(d, "continuous")
    for psi in np.random.default_rng(7).uniform(-20, 20, 24):
        assert max_real(d, float(psi), cont.gain(float(psi))) < -1e-3


def test_closed_loop_detects_a_bad_gain(lqi: Design) -> None:
    assert max_real(lqi, 0.0, np.zeros((4, 16))) >= 0.0  # open loop: integrators
    assert max_real(lqi, 0.0, -lqi.gain(0.0)) > 0.0


def test_closed_loop_augmentation(lqi: Design) -> None:
    acl = lqi.closed_loop(0.3, np.zeros((4, 16)))
    np.testing.assert_array_equal(acl[12:, :12], C_TRACKED)
    np.testing.assert_array_equal(acl[12:, 12:], np.zeros((4, 4)))


# --- schedules -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def continuous(vehicle: VehicleParams, inner_loop: InnerLoopParams) -> dict[str, tuple]:
    """LQI design and continuous schedule per design model (built once: hypothesis reuses)."""
    out = {}
    for kind in MODEL_KINDS:
        d = design(vehicle, inner_loop, kind)
        out[kind] = (d, make_schedule(d, "continuous"))
    return out


@pytest.mark.parametrize("kind", MODEL_KINDS)
@settings(deadline=None, max_examples=15, derandomize=True)
@given(psi=st.floats(-20, 20, allow_nan=False))
def test_continuous_schedule_equals_fresh_riccati(continuous: dict, kind: str,
                                                  psi: float) -> None:
    d, sched = continuous[kind]
    assert isinstance(sched, RotationSchedule)
    assert sched.kind == "continuous"
    assert rel_err(sched.gain(psi), d.gain(psi)) < 1e-9


def test_rotation_schedule_is_k0_times_t(lqi: Design) -> None:
    sched = RotationSchedule(lqi)
    for psi in (0.3, -2.0, 9.0):
        np.testing.assert_allclose(sched.gain(psi), lqi.gain(0.0) @ heading_rotation(psi, 16),
                                   atol=1e-12)
    lqr = Design(lqi.model, lqi.weights, integral=False)
    np.testing.assert_allclose(RotationSchedule(lqr).gain(1.0),
                               lqr.gain(0.0) @ heading_rotation(1.0, 12), atol=1e-12)
    assert RotationSchedule(lqr).gain(1.0).shape == (4, 12)


def test_max_rel_error_vs_care(lqi: Design, vehicle: VehicleParams,
                               inner_loop: InnerLoopParams) -> None:
    headings = np.random.default_rng(0).uniform(-4 * math.pi, 4 * math.pi, 32)
    for d in (lqi, design(vehicle, inner_loop, integral=False)):
        assert max_rel_error_vs_care(d, make_schedule(d, "continuous"), headings) <= 1e-8
    # and it does see a schedule that is off: the discrete one is not exact between points
    assert max_rel_error_vs_care(lqi, DiscreteSchedule(lqi), headings) > 1e-3


@pytest.mark.parametrize("change", ["drag", "weights"])
def test_asymmetric_design_uses_a_table(vehicle: VehicleParams, inner_loop: InnerLoopParams,
                                        change: str) -> None:
    if change == "drag":  # strong, unequal drag so the gain really is not a rotation
        v = dataclasses.replace(vehicle, trans_drag_n_s_m=(0.05, 0.2, 6.354e-4))
        d = design(v, inner_loop)
        assert not d.model.rotation_symmetric
    else:
        q = list(Weights().q_diag)
        q[S.Y] = 40.0
        d = design(vehicle, inner_loop, weights=Weights(q_diag=tuple(q)))
        assert not d.weights.xy_symmetric
    assert not d.rotation_exact
    sched = make_schedule(d, "continuous")
    assert not isinstance(sched, RotationSchedule)
    assert isinstance(sched, TableSchedule) and sched.kind == "continuous"
    with pytest.raises(ValueError, match="rotation"):
        RotationSchedule(d)
    rng = np.random.default_rng(3)
    for psi in rng.uniform(-20, 20, 12):
        assert rel_err(sched.gain(float(psi)), d.gain(float(psi))) < 1e-3
    # the rotation identity would be wrong here, so the test above means something
    k0 = d.gain(0.0)
    assert rel_err(k0 @ heading_rotation(1.0, 16), d.gain(1.0)) > 1e-3


def test_discrete_sectors(lqi: Design) -> None:
    disc = make_schedule(lqi, "discrete")
    assert isinstance(disc, DiscreteSchedule) and disc.kind == "discrete"
    sector = disc.sector
    assert sector(0.0) == 0
    assert sector(math.pi / 6 - 1e-9) == 0
    assert sector(math.pi / 6 + 1e-9) == 1
    assert sector(-1e-9) == 11
    assert sector(-1e-300) in (0, 11)
    assert sector(2 * math.pi + 0.1) == 0
    assert sector(-2 * math.pi + 0.1) == 0
    assert sector(math.pi) == 6
    assert sector(23 * math.pi / 12) == 11
    assert sector(2 * math.pi - 1e-9) == 11
    assert sector(10 * math.pi + math.pi / 2) == 3


@pytest.mark.parametrize("psi", [0.0, 0.3, math.pi / 6 + 1e-9, 2.0, 4.0, -1e-9, 6.2, 13.0, -7.0])
def test_discrete_gain_is_the_sector_centre_design(lqi: Design, psi: float) -> None:
    disc = DiscreteSchedule(lqi)
    k = disc.sector(psi)
    centre = math.pi / 12 + k * math.pi / 6
    np.testing.assert_allclose(disc.points_rad[k], centre)
    np.testing.assert_allclose(disc.gain(psi), lqi.gain(centre), rtol=0,
                               atol=1e-9 * np.abs(disc.gain(psi)).max())


def test_discrete_gain_is_piecewise_constant(lqi: Design) -> None:
    disc = DiscreteSchedule(lqi)
    np.testing.assert_array_equal(disc.gain(0.01), disc.gain(0.5))
    assert not np.array_equal(disc.gain(0.5), disc.gain(0.53))


def test_make_schedule_rejects_unknown_kind(lqi: Design) -> None:
    with pytest.raises(ValueError, match="schedule"):
        make_schedule(lqi, "smooth")  # type: ignore[arg-type]


# --- weight validation -----------------------------------------------------------------------


@pytest.mark.parametrize(("field", "value"), [
    ("q_diag", (10, 10, -10, 1, 1, 1, 1, 1, 10, 1, 1, 1)),
    ("q_diag", (10, 10, 10)),
    ("q_diag", (10, 10, 10, 1, 1, 1, 1, 1, math.nan, 1, 1, 1)),
    ("r_diag", (1e-3, -1e-3, 1e-3, 1e-3)),
    ("r_diag", (1e-3, 1e-3, 1e-3)),
    ("q_sigma_diag", (1e-3, 1e-3, -0.1, 0.1)),
    ("q_sigma_diag", (1e-3, 1e-3, 0.1, 0.1, 0.1)),
])
def test_weights_validation_names_the_field(field: str, value: tuple) -> None:
    with pytest.raises(ValueError, match=f"Weights.{field}"):
        Weights(**{field: value})


def test_zero_r_is_rejected() -> None:
    with pytest.raises(ValueError, match="Weights.r_diag must be > 0"):
        Weights(r_diag=(1e-3, 0.0, 1e-3, 1e-3))


def test_zero_q_entries_are_allowed() -> None:
    assert Weights(q_sigma_diag=(0.0, 0.0, 0.1, 0.1)).q_aug[12, 12] == 0.0
