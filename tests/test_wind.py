"""Wind: Dryden scales and statistics, the turbulence of the mean wind, the axes of the turbulence,
1-cosine gusts, validation."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from quadmodel.wind import KNOT_M_S, MEAN_WIND, Gust, WindField, WindParams

MODERATE_5 = WindParams(mean_enu_m_s=(5.0, 0.0, 0.0), turbulence="moderate")


def run(params: WindParams, seed: int, steps: int, dt_s: float = 1e-3) -> np.ndarray:
    field = WindField(params, np.random.default_rng(seed), dt_s)
    return np.array([field.step() for _ in range(steps)])


@pytest.fixture(scope="module")
def moderate_uvw() -> np.ndarray:
    """600 correlation times of u (L_u / V = 7.3 s) at dt 0.01 s: (u, v, w) per step."""
    field = WindField(MODERATE_5, np.random.default_rng(7), 0.01)
    t_u = MODERATE_5.dryden().length_m[0] / 5.0
    return np.array([field.turbulence_uvw_m_s() for _ in range(round(600 * t_u / 0.01))
                     if field.step()])


def autocorrelation(x: np.ndarray, lag: int) -> float:
    return float(np.dot(x[:-lag], x[lag:]) / (len(x) - lag) / np.mean(x * x))


def test_sigmas_of_a_long_run_match_dryden(moderate_uvw: np.ndarray) -> None:
    sigma = MODERATE_5.dryden().sigma_m_s
    assert moderate_uvw.std(axis=0) == pytest.approx(sigma, rel=0.10)


def test_correlation_follows_the_dryden_autocorrelations(moderate_uvw: np.ndarray) -> None:
    (_, l_v, l_w), v = MODERATE_5.dryden().length_m, 5.0
    t_u = MODERATE_5.dryden().length_m[0] / v
    assert autocorrelation(moderate_uvw[:, 0], round(t_u / 0.01)) == pytest.approx(
        math.exp(-1.0), abs=0.1)
    for axis, length in ((1, l_v), (2, l_w)):       # R(tau) / sigma^2 = (1 - x/2) e^-x
        for x in (0.5, 1.0, 2.0):
            lag = round(x * length / v / 0.01)
            assert autocorrelation(moderate_uvw[:, axis], lag) == pytest.approx(
                (1.0 - x / 2.0) * math.exp(-x), abs=0.1), (axis, x)


def test_scales_match_the_formulas_by_hand() -> None:
    floor = WindParams(turbulence="moderate", altitude_m=0.0).dryden()   # 10 ft, k = 0.18523
    assert floor.sigma_m_s[2] == pytest.approx(0.1 * 30 * KNOT_M_S)      # 1.5433 m/s
    assert floor.sigma_m_s[:2] == pytest.approx((3.02953, 3.02953), rel=1e-5)
    assert floor.length_m == pytest.approx((23.0548, 23.0548, 3.048), rel=1e-5)
    top = WindParams(turbulence="severe", altitude_m=400.0).dryden()     # 1000 ft, k = 1
    assert top.sigma_m_s == pytest.approx((0.1 * 45 * KNOT_M_S,) * 3)
    assert top.length_m == pytest.approx((304.8,) * 3)
    light = WindParams(turbulence="light", altitude_m=30.48).dryden()    # 100 ft, k = 0.2593
    assert light.sigma_m_s == pytest.approx((1.32406, 1.32406, 0.771666), rel=1e-5)
    assert light.length_m == pytest.approx((153.9756, 153.9756, 30.48), rel=1e-5)
    numeric = WindParams(turbulence=1.2, altitude_m=30.48).dryden()
    assert numeric.sigma_m_s == pytest.approx((1.2, 1.2, 1.2 * 0.2593 ** 0.4))
    assert WindParams((3.0, 4.0, 0.0)).dryden().airspeed_m_s == 5.0
    assert WindParams().dryden().airspeed_m_s == 1.0
    assert WindParams((0.5, 0.0, 0.0), min_airspeed_m_s=2.0).dryden().airspeed_m_s == 2.0


@pytest.mark.parametrize(("mean", "u_axis"), [((0.0, 5.0, 0.0), (0.0, 1.0)),
                                               ((3.0, -4.0, 1.0), (0.6, -0.8)),
                                               ((0.05, 0.0, 0.0), (1.0, 0.0))])
def test_turbulence_axes_follow_the_mean_wind(mean: tuple[float, float, float],
                                              u_axis: tuple[float, float]) -> None:
    field = WindField(WindParams(mean, turbulence="severe"), np.random.default_rng(3))
    c, s = u_axis
    for _ in range(50):
        e, n, up = field.step()
        u, v, w = field.turbulence_uvw_m_s()
        assert (e, n, up) == pytest.approx((mean[0] + c * u - s * v, mean[1] + s * u + c * v,
                                            mean[2] + w), abs=1e-12)
        assert field.wind_enu_m_s == (e, n, up)


def test_gust_is_a_full_one_minus_cosine() -> None:
    amplitude = (2.0, -4.0, 1.0)
    field = WindField(WindParams((1.0, 0.0, 0.0), gusts=(Gust(1.0, 2.0, amplitude),)),
                      np.random.default_rng(0))
    at = {}                                                      # wind by ms
    for _ in range(3600):
        wind = field.step()
        at[round(field.t_s * 1000)] = wind
    gust = {ms: np.subtract(at[ms], (1.0, 0.0, 0.0)) for ms in (500, 1000, 1500, 2000, 3000, 3500)}
    for ms in (500, 1000, 3000, 3500):
        assert gust[ms] == pytest.approx((0.0, 0.0, 0.0), abs=1e-12), ms
    assert gust[1500] == pytest.approx(np.multiply(amplitude, 0.5))
    assert gust[2000] == pytest.approx(amplitude)
    assert field.t_s == pytest.approx(3.6)


def test_seeded_runs_reproduce_and_seeds_differ() -> None:
    a, b, c = (run(MODERATE_5, seed, 2000) for seed in (11, 11, 12))
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def mil_f_8785c_sigmas(w20_m_s: float, altitude_m: float) -> tuple[float, float]:
    """(sigma_u = sigma_v, sigma_w) by MIL-F-8785C 3.7, written out from the standard."""
    h_ft = min(max(altitude_m / 0.3048, 10.0), 1000.0)
    sigma_w = 0.1 * w20_m_s
    return sigma_w / (0.177 + 0.000823 * h_ft) ** 0.4, sigma_w


@pytest.mark.parametrize(("mean", "altitude_m"), [((5.0, 0.0, 0.0), 3.0), ((4.0, 3.0, 0.0), 3.0),
                                                  ((0.0, -3.0, 0.0), 30.48),
                                                  ((3.0, 4.0, 2.0), 100.0),
                                                  ((6.0, 8.0, 0.0), 400.0)])
def test_the_turbulence_of_the_mean_wind_follows_its_speed(
        mean: tuple[float, float, float], altitude_m: float) -> None:
    """W20 is the mean wind's horizontal speed (the mean is the same at every height)."""
    scales = WindParams(mean, MEAN_WIND, altitude_m).dryden()
    sigma_uv, sigma_w = mil_f_8785c_sigmas(math.hypot(mean[0], mean[1]), altitude_m)
    assert scales.sigma_m_s == pytest.approx((sigma_uv, sigma_uv, sigma_w), rel=1e-12)
    assert WindParams(mean, MEAN_WIND, altitude_m).w20_m_s() == math.hypot(mean[0], mean[1])
    # by hand: 5 m/s at the 10 ft floor (k = 0.18523): sigma_w 0.5, sigma_u 0.5 / k^0.4
    five = WindParams((5.0, 0.0, 0.0), MEAN_WIND, 0.0).dryden().sigma_m_s
    assert five == pytest.approx((0.98149, 0.98149, 0.5), rel=1e-5)


def test_the_named_levels_are_the_mean_wind_of_their_w20() -> None:
    for level, knots in (("light", 15.0), ("moderate", 30.0), ("severe", 45.0)):
        wind = (knots * KNOT_M_S * 0.6, knots * KNOT_M_S * 0.8, 0.0)
        assert WindParams(wind, MEAN_WIND).dryden().sigma_m_s == pytest.approx(
            WindParams(wind, level).dryden().sigma_m_s, rel=1e-12)
        assert WindParams(turbulence=level).w20_m_s() == knots * KNOT_M_S
    assert WindParams(turbulence=1.0).w20_m_s() is None


def test_a_wind_table_is_as_turbulent_as_its_mean_unless_told() -> None:
    mean = {"mean_enu_m_s": [5.0, 0.0, 0.0], "altitude_m": 3.0}
    follows = WindParams.from_table(mean, "w")
    assert follows.turbulence == MEAN_WIND
    sigma_uv, sigma_w = mil_f_8785c_sigmas(5.0, 3.0)
    assert follows.dryden().sigma_m_s == pytest.approx((sigma_uv, sigma_uv, sigma_w))
    # an explicit level or sigma overrides it, 0 asks for a steady wind
    moderate = WindParams.from_table({**mean, "turbulence": "moderate"}, "w").dryden()
    assert moderate.sigma_m_s[0] == pytest.approx(3.02953, rel=1e-5)
    assert WindParams.from_table({**mean, "turbulence": 0.4}, "w").dryden().sigma_m_s[:2] == (
        0.4, 0.4)
    steady = WindParams.from_table({**mean, "turbulence": 0}, "w")
    assert not steady.active and steady.dryden().sigma_m_s[0] == 0.0
    # no mean wind: nothing to follow, the default world
    assert WindParams.from_table({"altitude_m": 3.0}, "w").turbulence == 0.0
    with pytest.raises(ValueError, match=r"^w: wind.turbulence must be light, moderate, severe, "
                                         r"mean-wind or a sigma >= 0 in m/s, got 'windy'$"):
        WindParams.from_table({**mean, "turbulence": "windy"}, "w")


def test_the_turbulence_of_no_horizontal_wind_is_none() -> None:
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    for mean in ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)):
        params = WindParams(mean, MEAN_WIND)
        assert not params.turbulent and not params.active
        field = WindField(params, rng)
        assert all(field.step() == mean for _ in range(10))
    assert rng.bit_generator.state == before
    assert WindParams((0.5, 0.0, 0.0), MEAN_WIND).turbulent


def test_a_constant_mean_is_exact_and_draws_nothing() -> None:
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    params = WindParams((1.5, -2.0, 0.25))
    field = WindField(params, rng)
    assert not params.active and WindParams(turbulence="light").active
    assert WindParams(gusts=(Gust(0.0, 1.0, (1.0, 0.0, 0.0)),)).active
    assert all(field.step() == (1.5, -2.0, 0.25) for _ in range(100))
    assert field.turbulence_uvw_m_s() == (0.0, 0.0, 0.0)
    assert rng.bit_generator.state == before


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"turbulence": "x"}, ("wind.turbulence must be light, moderate, severe, mean-wind or a "
                           "sigma >= 0 in m/s, got 'x'")),
    ({"turbulence": "mean_wind"}, "wind.turbulence must be"),
    ({"turbulence": "Moderate"}, "wind.turbulence must be"),
    ({"turbulence": math.inf}, "wind.turbulence must be"),
    ({"turbulence": -0.5}, "wind.turbulence must be"),
    ({"turbulence": True}, "wind.turbulence must be"),
    ({"mean_enu_m_s": (1.0, 2.0)}, "wind.mean_enu_m_s must be 3 finite numbers"),
    ({"mean_enu_m_s": (1.0, math.nan, 0.0)}, "wind.mean_enu_m_s must be 3 finite numbers"),
    ({"altitude_m": -1.0}, "wind.altitude_m must be a finite number >= 0"),
    ({"min_airspeed_m_s": 0.0}, "wind.min_airspeed_m_s must be a finite number > 0"),
    ({"gusts": ((1.0, 2.0, (0, 0, 0)),)}, "wind.gusts must be a sequence of Gust"),
])
def test_validation_names_the_field(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        WindParams(**kwargs)


def test_gust_and_field_validation() -> None:
    with pytest.raises(ValueError, match="gust.duration_s must be a finite number > 0"):
        Gust(1.0, 0.0, (1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="gust.amplitude_enu_m_s must be 3 finite numbers"):
        Gust(1.0, 1.0, (1.0, 0.0))
    with pytest.raises(ValueError, match="dt_s must be a finite number > 0"):
        WindField(WindParams(), np.random.default_rng(0), 0.0)


def test_from_table() -> None:
    table = {"mean_enu_m_s": [2.0, 1.0, 0.0], "turbulence": "light", "altitude_m": 10.0,
             "gusts": [{"t_s": 1.0, "duration_s": 0.5, "amplitude_enu_m_s": [0.0, 3.0, 0.0]}]}
    params = WindParams.from_table(table, "run.toml [wind]")
    assert params == WindParams((2.0, 1.0, 0.0), "light", 10.0,
                                gusts=(Gust(1.0, 0.5, (0.0, 3.0, 0.0)),))
    assert WindParams.from_table({}, "w") == WindParams()
    with pytest.raises(ValueError, match=r"^run.toml \[wind\]: unknown field\(s\) gust; known: "
                                         "altitude_m, gusts, mean_enu_m_s, min_airspeed_m_s, "
                                         "turbulence$"):
        WindParams.from_table({"gust": []}, "run.toml [wind]")
    with pytest.raises(ValueError, match=r"^w gusts\[0\]: missing field\(s\) duration_s"):
        WindParams.from_table({"gusts": [{"t_s": 1.0, "amplitude_enu_m_s": [0, 0, 0]}]}, "w")
    with pytest.raises(ValueError, match=r"^w gusts\[0\]: unknown field\(s\) peak; known: "):
        WindParams.from_table({"gusts": [{"peak": 1.0}]}, "w")
    with pytest.raises(ValueError, match=r"^w gusts\[0\]: gust.duration_s must be a finite"):
        WindParams.from_table({"gusts": [{"t_s": 0, "duration_s": -1,
                                          "amplitude_enu_m_s": [0, 0, 0]}]}, "w")
    with pytest.raises(ValueError, match="^w: wind.gusts must be a list of tables"):
        WindParams.from_table({"gusts": {"t_s": 0}}, "w")
    with pytest.raises(ValueError, match="^w: wind.turbulence must be light"):
        WindParams.from_table({"turbulence": "calm"}, "w")
