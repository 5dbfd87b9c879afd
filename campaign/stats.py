"""A campaign's statistics, each with its 95 % interval, from scipy.stats. Pure.

- A rate (success, undetected failure, wins): Wilson's score interval,
  ``binomtest(k, n).proportion_ci(method="wilson")``.
- A percentile over the cases: the distribution-free order-statistic interval of
  ``quantile_test(...).confidence_interval()`` (the order statistics whose ranks bound the
  binomial count of cases below the quantile). A percentile whose interval reaches beyond the
  sample (n too small: the p95 needs 72 cases, the p99 368) is not resolved and has no value.
- The median of paired ratios: a percentile bootstrap (``bootstrap(method="percentile")``,
  seeded; the jackknife behind BCa is not consistent for a median).
- Paired tests: Wilcoxon's signed-rank test on the paired RMSE differences, McNemar's exact
  test on the failures (the binomial test of the discordant pairs at 1/2).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
PERCENTILES = (50, 95, 99)
RATE_METHOD = "wilson"
N_RESAMPLES = 9999
#: what results.json says of its intervals
METHODS = {
    "confidence": CONFIDENCE,
    "rate": "Wilson score interval (scipy.stats.binomtest(k, n).proportion_ci(method='wilson'))",
    "percentile": "distribution-free order-statistic interval (scipy.stats.quantile_test's "
                  "confidence_interval); null with a note when n cannot resolve it",
    "ratio": f"percentile bootstrap of the median, {N_RESAMPLES} resamples "
             "(scipy.stats.bootstrap)",
    "wilcoxon": "signed-rank test on the paired RMSE differences, two-sided "
                "(scipy.stats.wilcoxon)",
    "mcnemar": "exact: binomial test of the discordant failures at 1/2, two-sided "
               "(scipy.stats.binomtest)",
}


def rate_ci(k: int, n: int) -> list[float] | None:
    """The 95 % interval of a rate of k in n (None for n = 0)."""
    if n == 0:
        return None
    ci = stats.binomtest(k, n).proportion_ci(CONFIDENCE, method=RATE_METHOD)
    return [float(ci.low), float(ci.high)]


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _interval(x: np.ndarray, q: int) -> tuple[float, float]:
    ci = stats.quantile_test(x, p=q / 100.0).confidence_interval(CONFIDENCE)
    return float(ci.low), float(ci.high)


@functools.lru_cache(maxsize=None)
def cases_needed(q: int) -> int:
    """The fewest cases whose order statistics bound the q-th percentile (both ends)."""
    def resolved(n: int) -> bool:
        return not any(math.isnan(v) for v in _interval(np.arange(float(n)), q))
    lo, hi = 1, 2
    while not resolved(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:  # resolved(hi), not resolved(lo) (resolution grows with n)
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if resolved(mid) else (mid, hi)
    return hi


def percentiles(values: Sequence[float | None]) -> dict[str, Any]:
    """``pQ``, ``pQ_ci95`` ([low, high]) and, where ``pQ`` is null, ``pQ_note`` for Q in 50,
    95, 99, over every case; a failed case (None) counts as worse than any success.

    A value or bound that falls on failures is null (note "failed" on the value), so a
    controller that fails the hard cases cannot look better for it. A percentile that n cases
    cannot bound (its interval would reach beyond the worst case, or below the best) is null
    with a null interval and the note "n too small (needs n >= N)"."""
    out: dict[str, Any] = {}
    a = np.array([math.inf if v is None else v for v in values], dtype=float)
    for q in PERCENTILES:
        key = f"p{q}"
        low, high = _interval(a, q) if len(a) else (math.nan, math.nan)
        if math.isnan(low) or math.isnan(high):
            out[key], out[f"{key}_ci95"] = None, None
            out[f"{key}_note"] = f"n too small (needs n >= {cases_needed(q)})"
            continue
        out[key] = _finite(float(np.percentile(a, q, method="higher")))
        out[f"{key}_ci95"] = [_finite(low), _finite(high)]
        if out[key] is None:
            out[f"{key}_note"] = "failed"
    return out


def median_ci(x: Sequence[float], rng: np.random.Generator) -> list[float] | None:
    """The percentile bootstrap's 95 % interval of the median of x (None below 2 values)."""
    if len(x) < 2:
        return None
    res = stats.bootstrap((np.asarray(x, dtype=float),), np.median, confidence_level=CONFIDENCE,
                          n_resamples=N_RESAMPLES, method="percentile", batch=500, rng=rng)
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def paired(a: str, b: str, rows_a: Mapping[int, Mapping[str, Any]],
           rows_b: Mapping[int, Mapping[str, Any]], rng: np.random.Generator) -> dict[str, Any]:
    """Controllers a and b on the cases both flew (the same world seed): the per-case RMSE
    ratio a/b (its median and interval, over the cases both finished), Wilcoxon's test on the
    RMSE differences, McNemar's on the failures, and the share of cases each wins (the lower
    true RMSE, or finishing where the other failed; both failed or equal: a tie)."""
    ids = sorted(set(rows_a) & set(rows_b))
    ok_a = np.array([bool(rows_a[i]["ok"]) for i in ids], dtype=bool)
    ok_b = np.array([bool(rows_b[i]["ok"]) for i in ids], dtype=bool)
    both = [i for i, x, y in zip(ids, ok_a, ok_b) if x and y]
    ra = np.array([rows_a[i]["rmse_m"] for i in both], dtype=float)
    rb = np.array([rows_b[i]["rmse_m"] for i in both], dtype=float)
    ratio = ra / rb
    d = ra - rb
    if np.any(d != 0.0):
        w = stats.wilcoxon(ra, rb)
        wilcoxon = {"cases": int(np.count_nonzero(d)), "statistic": float(w.statistic),
                    "p_value": float(w.pvalue), "median_difference_m": float(np.median(d))}
    else:  # no difference to rank
        wilcoxon = {"cases": 0, "statistic": None, "p_value": None,
                    "median_difference_m": float(np.median(d)) if len(d) else None}
    only_a, only_b = int(np.sum(~ok_a & ok_b)), int(np.sum(ok_a & ~ok_b))
    n = len(ids)
    wins_a = only_b + int(np.sum(ra < rb))
    wins_b = only_a + int(np.sum(rb < ra))
    return {
        "controllers": [a, b],
        "cases": n,
        "rmse_ratio": {"cases": len(both),
                       "median": float(np.median(ratio)) if len(both) else None,
                       "median_ci95": median_ci(ratio, rng)},
        "wilcoxon": wilcoxon,
        "mcnemar": {f"{a}_only_failed": only_a, f"{b}_only_failed": only_b,
                    "both_failed": int(np.sum(~ok_a & ~ok_b)),
                    "p_value": (float(stats.binomtest(only_a, only_a + only_b).pvalue)
                                if only_a + only_b else 1.0)},
        "wins": {a: {"count": wins_a, "share": wins_a / n if n else None,
                     "share_ci95": rate_ci(wins_a, n)},
                 b: {"count": wins_b, "share": wins_b / n if n else None,
                     "share_ci95": rate_ci(wins_b, n)},
                 "ties": n - wins_a - wins_b},
    }
