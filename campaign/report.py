"""A campaign's results: results.json, report.md and the plots (CDF of the RMSE per controller,
RMSE against each dispersed parameter, where the failures lie). The statistics and their
intervals are campaign.stats'."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from campaign.config import DISPERSIONS, CampaignConfig, stream
from campaign.inprocess import MAX_ERROR_M
from campaign.stats import METHODS, cases_needed, paired, percentiles, rate_ci

#: each dispersed parameter's unit, for the tables and the plots' axes
UNITS = {"mass_scale": "ratio", "inertia_scale": "ratio", "inner_loop_gain_scale": "ratio",
         "motor_time_constant_s": "s", "drag_scale": "ratio", "wind_mean_m_s": "m/s",
         "turbulence_sigma_m_s": "m/s", "estimator_noise_scale": "ratio",
         "link_latency_s": "s", "hover_thrust_error": "fraction"}


def estimate_failed(r: dict[str, Any]) -> bool:
    """The app's own view of a case: its estimate passed the app's tracking-lost error, or it
    has no estimate-based metrics (the flight stopped on an error the app sees)."""
    e = r.get("max_error_est_m")
    return r.get("rmse_est_m") is None or e is None or e > MAX_ERROR_M


def aggregate(cfg: CampaignConfig, cases: list[dict[str, Any]]) -> dict[str, Any]:
    """Per controller, over the cases it flew (an engine error is no case): the success rate,
    the true RMSE and worst-error percentiles and the estimate-based RMSE's (the app's view),
    each with its 95 % interval; the undetected failures; the failures."""
    out: dict[str, Any] = {}
    for c in cfg.controllers:
        rows = [r for r in cases if r["controller"] == c and "error" not in r]
        n_ok = sum(1 for r in rows if r["ok"])
        hidden = [r["case"] for r in rows if not r["ok"] and not estimate_failed(r)]
        out[c] = {
            "cases": len(rows),
            "success_rate": n_ok / len(rows) if rows else None,
            "success_rate_ci95": rate_ci(n_ok, len(rows)),
            "rmse_m": percentiles([r["rmse_m"] if r["ok"] else None for r in rows]),
            "max_error_m": percentiles([r["max_error_m"] if r["ok"] else None for r in rows]),
            "rmse_est_m": percentiles([None if estimate_failed(r) else r["rmse_est_m"]
                                       for r in rows]),
            "undetected_failures": {"count": len(hidden),
                                    "rate": len(hidden) / len(rows) if rows else None,
                                    "rate_ci95": rate_ci(len(hidden), len(rows)),
                                    "cases": hidden},
            "failures": [{"case": r["case"], "reason": r["reason"]} for r in rows
                         if not r["ok"]],
        }
    return out


def compare(cfg: CampaignConfig, cases: list[dict[str, Any]]) -> dict[str, Any]:
    """Every pair of the config's controllers, in its order: ``A_vs_B`` (campaign.stats.paired
    on the cases both flew; the bootstrap seeded from the campaign's seed and the pair)."""
    by = {c: {r["case"]: r for r in cases if r["controller"] == c and "error" not in r}
          for c in cfg.controllers}
    out = {}
    for a, b in itertools.combinations(cfg.controllers, 2):
        key = f"{a}_vs_{b}"
        out[key] = paired(a, b, by[a], by[b], stream(cfg.seed, f"paired {key}", 0))
    return out


def write_results(cfg: CampaignConfig, cases: list[dict[str, Any]], out: Path,
                  extra: dict[str, Any], plots: bool = True) -> dict[str, Any]:
    summary = aggregate(cfg, cases)
    pairs = compare(cfg, cases)
    errors = [{k: r[k] for k in ("case", "controller", "error", "traceback")}
              for r in cases if "error" in r]
    data = {"config": {"source": cfg.source, "controllers": list(cfg.controllers),
                       "trajectory": cfg.trajectory, "duration_s": cfg.duration_s,
                       "n": cfg.n, "seed": cfg.seed,
                       "dispersions": {k: {"dist": d.dist, "low": d.low, "high": d.high,
                                           "mean": d.mean, "std": d.std}
                                       for k, d in cfg.dispersions.items()}},
            "methods": METHODS, "controllers": summary, "paired": pairs, "errors": errors,
            **extra, "cases": [r for r in cases if "error" not in r]}
    (out / "results.json").write_text(json.dumps(data, indent=1) + "\n", "utf-8")
    (out / "report.md").write_text(markdown(cfg, summary, pairs, extra, errors, plots),
                                   "utf-8")
    if plots:
        figures(cfg, cases, out)
    return data


def _num(v: float | None, unit: str = "") -> str:
    return "failed" if v is None else f"{v:.3f}{unit}"


def _pct(p: dict[str, Any], q: int) -> str:
    """A percentile and its interval for the report: value (low-high), "failed" or why not."""
    v, ci = p[f"p{q}"], p[f"p{q}_ci95"]
    if ci is None:
        return "not resolved"
    return f"{_num(v)} ({_num(ci[0])}-{_num(ci[1])})"


def _share(v: float | None, ci: list[float] | None) -> str:
    if v is None or ci is None:
        return "n/a"
    return f"{100 * v:.1f} ({100 * ci[0]:.1f}-{100 * ci[1]:.1f})"


def markdown(cfg: CampaignConfig, summary: dict[str, Any], pairs: dict[str, Any],
             extra: dict[str, Any], errors: list[dict[str, Any]] | None = None,
             plots: bool = False) -> str:
    n = max(s["cases"] for s in summary.values())
    lines = [f"# Campaign: {cfg.trajectory}, {cfg.duration_s:g} s of tracking, {n} cases, "
             f"seed {cfg.seed}", ""]
    if errors:
        lines += [f"**{len(errors)} flight(s) raised an error in the engine** (a bug, not a "
                  "failure: in no rate or percentile; results.json `errors` has their "
                  "tracebacks):", ""]
        lines += [f"- case {e['case']} ({e['controller']}): {e['error']}" for e in errors[:20]]
        lines += [""]
    lines += ["Every figure with its 95 % interval in parentheses: a rate's is Wilson's, a "
              "percentile's the distribution-free order-statistic interval. The true metrics "
              "count a failed case as worse than any success (\"failed\": the percentile falls "
              "on failures); \"not resolved\": too few cases to bound that percentile (the "
              f"p95 needs {cases_needed(95)}, the p99 {cases_needed(99)}).", "",
              "| controller | cases | success [%] | undetected failures [%] (count) |",
              "|---|---|---|---|"]
    for c, s in summary.items():
        u = s["undetected_failures"]
        lines.append(f"| {c} | {s['cases']} | "
                     f"{_share(s['success_rate'], s['success_rate_ci95'])} | "
                     f"{_share(u['rate'], u['rate_ci95'])} ({u['count']}) |")
    for key, title in (("rmse_m", "True RMSE [m]"), ("max_error_m", "True max error [m]"),
                       ("rmse_est_m", "Estimate-based RMSE [m] (the app's own view: a case "
                                      "fails when its estimate's error passes "
                                      f"{MAX_ERROR_M:g} m)")):
        lines += ["", f"{title}:", "", "| controller | p50 | p95 | p99 |", "|---|---|---|---|"]
        lines += [f"| {c} | {_pct(s[key], 50)} | {_pct(s[key], 95)} | {_pct(s[key], 99)} |"
                  for c, s in summary.items()]
    if pairs:
        lines += ["", "Paired (each case flown by both in the same world): the true RMSE ratio "
                  "A/B, median (bootstrap interval) over the cases both finished; Wilcoxon's "
                  "signed-rank p on the RMSE differences; the share of cases each wins [%]; "
                  "the cases only one failed and McNemar's exact p.", "",
                  "| A vs B | cases | RMSE ratio A/B | Wilcoxon p | A wins [%] | B wins [%] | "
                  "only A failed | only B failed | McNemar p |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for key, p in pairs.items():
            a, b = p["controllers"]
            r, w, m = p["rmse_ratio"], p["wilcoxon"], p["mcnemar"]
            ratio = ("n/a" if r["median"] is None else
                     f"{r['median']:.3f}" + ("" if r["median_ci95"] is None else
                                             f" ({r['median_ci95'][0]:.3f}-"
                                             f"{r['median_ci95'][1]:.3f})"))
            wp = "n/a" if w["p_value"] is None else f"{w['p_value']:.2g}"
            lines.append(f"| {a} vs {b} | {p['cases']} | {ratio} | {wp} | "
                         f"{_share(p['wins'][a]['share'], p['wins'][a]['share_ci95'])} | "
                         f"{_share(p['wins'][b]['share'], p['wins'][b]['share_ci95'])} | "
                         f"{m[f'{a}_only_failed']} | {m[f'{b}_only_failed']} | "
                         f"{m['p_value']:.2g} |")
    lines += ["", "Dispersions:", "", "| parameter | distribution | meaning |", "|---|---|---|"]
    for name, d in cfg.dispersions.items():
        dist = (f"{d.low:g}" if d.dist == "fixed" else
                f"normal({d.mean:g}, {d.std:g}) in [{d.low:g}, {d.high:g}]"
                if d.dist == "normal" else f"{d.dist} [{d.low:g}, {d.high:g}]")
        lines.append(f"| {name} [{UNITS[name]}] | {dist} | {DISPERSIONS[name][0]} |")
    if plots:
        lines += ["", "Figures:", "",
                  "- `cdf_rmse.png`: the CDF of the RMSE [m] over all cases, true (solid) and "
                  "the estimate's (dashed); a curve that stops short of 1 has failures;",
                  "- `rmse_vs_params.png`: the true RMSE [m] against each dispersed parameter "
                  "(in its unit, as in the table above); crosses are failed cases, at their "
                  "RMSE up to the failure;",
                  "- `failures.png`: the failure rate [%] in equal-count bins of each parameter, "
                  "with Wilson 95 % intervals."]
    for c, s in summary.items():
        if s["failures"]:
            lines += ["", f"Failures of {c} ({len(s['failures'])}):", ""]
            lines += [f"- case {x['case']}: {x['reason']}" for x in s["failures"][:20]]
    if "wall_time_s" in extra:
        runs = extra.get("runs", [])
        total = (f"; the campaign's {len(runs)} runs into this DIR (it was resumed) took "
                 f"{extra['total_wall_time_s']:.1f} s in all" if len(runs) > 1 else "")
        lines += ["", f"Wall time {extra['wall_time_s']:.1f} s on {extra.get('engine', '?')}"
                  f"{total}."]
        for k, r in enumerate(runs):
            if r["forced"]:
                lines += ["", f"**Run {k + 1} added to results flown by other code (--force):** "
                          f"{'; '.join(r['differs'])}."]
    if extra.get("validation"):
        v = extra["validation"]
        lines += ["", f"MAVLink validation of {len(v['cases'])} cases: the RMSE in-process "
                  f"over the RMSE over MAVLink (both the estimate's), median "
                  f"{_num(v['ratio_p50'])}, worst {_num(v['ratio_worst'])}.", "",
                  "| case | controller | rmse in-process [m] | rmse MAVLink [m] |",
                  "|---|---|---|---|"]
        lines += [f"| {x['case']} | {x['controller']} | {_num(x['rmse_inprocess_m'])} | "
                  f"{_num(x['rmse_mavlink_m'])} |" for x in v["cases"]]
    return "\n".join(lines) + "\n"


def failure_bins(values: list[float], failed: list[bool], n_bins: int
                 ) -> list[dict[str, Any]]:
    """The failure rate in each of n_bins equal-count bins of a parameter's values (fewer when
    values repeat), with Wilson's interval: [{low, high, cases, failures, rate, rate_ci95}]."""
    v = np.asarray(values, dtype=float)
    bad = np.asarray(failed, dtype=bool)
    edges = np.unique(np.quantile(v, np.linspace(0.0, 1.0, n_bins + 1)))
    if len(edges) < 2:  # one value: one bin
        edges = np.array([v.min(), v.max()])
    k = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(edges) - 2)
    out = []
    for b in range(len(edges) - 1):
        m, f = int(np.sum(k == b)), int(np.sum(bad[k == b]))
        if m:
            out.append({"low": float(edges[b]), "high": float(edges[b + 1]), "cases": m,
                        "failures": f, "rate": f / m, "rate_ci95": rate_ci(f, m)})
    return out


def rmse_points(cases: list[dict[str, Any]], controller: str, name: str, top: float
                ) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """rmse_vs_params.png's points: (parameter, true RMSE) of the cases ``controller``
    finished, and of those it failed (the RMSE up to the failure; ``top`` without one)."""
    rs = [r for r in cases if r["controller"] == controller and "error" not in r]
    return ([(r["params"][name], r["rmse_m"]) for r in rs if r["ok"]],
            [(r["params"][name], top if r["rmse_m"] is None else r["rmse_m"])
             for r in rs if not r["ok"]])


def figures(cfg: CampaignConfig, cases: list[dict[str, Any]], out: Path) -> None:
    """cdf_rmse.png, rmse_vs_params.png and failures.png (units on every axis)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = [r for r in cases if "error" not in r]  # an engine error is no case
    colors = {c: f"C{k}" for k, c in enumerate(cfg.controllers)}
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    for c in cfg.controllers:
        rows = [r for r in cases if r["controller"] == c]
        for key, style, label in (("rmse_m", "-", c), ("rmse_est_m", "--", f"{c} (estimate)")):
            v = np.sort([r[key] for r in rows if (r["ok"] if key == "rmse_m" else
                                                  not estimate_failed(r))])
            if len(v):  # over all cases: a curve that stops short of 1 has failures
                ax.step(v, np.arange(1, len(v) + 1) / len(rows), style, where="post",
                        color=colors[c], label=label)
    ax.set(xscale="log", xlabel="RMSE [m]", ylabel="fraction of cases [-]",
           title="CDF of the RMSE: true (solid), the estimate's (dashed)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.savefig(out / "cdf_rmse.png", dpi=110)
    plt.close(fig)
    names = [n for n, d in cfg.dispersions.items() if d.dist != "fixed"]
    if not names:
        return
    cols = min(3, len(names))
    rows_n = math.ceil(len(names) / cols)
    finite = [r["rmse_m"] for r in cases if r["rmse_m"] is not None]
    top = 1.5 * max(finite) if finite else 1.0  # where a failure without metrics is drawn
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.2 * rows_n), squeeze=False,
                             constrained_layout=True)
    for ax, name in zip(axes.ravel(), names):
        for c in cfg.controllers:
            ok, bad = rmse_points(cases, c, name, top)
            if ok:
                ax.scatter(*zip(*ok), s=6, alpha=0.5, color=colors[c], label=c)
            if bad:
                ax.scatter(*zip(*bad), s=28, marker="x", color=colors[c],
                           label=f"{c} failed")
        ax.set(xlabel=f"{name} [{UNITS[name]}]", ylabel="true RMSE [m]", yscale="log")
        if cfg.dispersions[name].dist == "loguniform":
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle("True RMSE against each dispersed parameter (x: failed, its RMSE up to the "
                 f"failure; at {top:.2g} m: failed without metrics)")
    fig.savefig(out / "rmse_vs_params.png", dpi=100)
    plt.close(fig)
    n_bins = max(2, min(10, cfg.n // 30))
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.0 * rows_n), squeeze=False,
                             constrained_layout=True)
    for ax, name in zip(axes.ravel(), names):
        for j, c in enumerate(cfg.controllers):
            rs = [r for r in cases if r["controller"] == c]
            if not rs:
                continue
            bins = failure_bins([r["params"][name] for r in rs], [not r["ok"] for r in rs],
                                n_bins)
            frac = (j + 1) / (len(cfg.controllers) + 1)  # the controllers side by side
            x = [b["low"] + frac * (b["high"] - b["low"]) for b in bins]
            y = np.array([100 * b["rate"] for b in bins])
            ci = np.array([[100 * b["rate_ci95"][0], 100 * b["rate_ci95"][1]] for b in bins])
            ax.errorbar(x, y, yerr=[y - ci[:, 0], ci[:, 1] - y], fmt="o", ms=4, capsize=3,
                        color=colors[c], label=c)
            if j == 0:  # the bins, shaded in turn
                for b in bins[::2]:
                    ax.axvspan(b["low"], b["high"], color="0.93", lw=0, zorder=0)
        ax.set(xlabel=f"{name} [{UNITS[name]}]", ylabel="failure rate [%]")
        ax.set_ylim(bottom=0.0)
        if cfg.dispersions[name].dist == "loguniform":
            ax.set_xscale("log")
        ax.grid(alpha=0.3, axis="y")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle(f"Failure rate in up to {n_bins} equal-count bins (shaded in turn) of each "
                 "parameter, with Wilson 95 % intervals")
    fig.savefig(out / "failures.png", dpi=100)
    plt.close(fig)
