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
    (out / "report.md").write_text(markdown(cfg, summary, pairs, extra, errors), "utf-8")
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
             extra: dict[str, Any], errors: list[dict[str, Any]] | None = None) -> str:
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


def figures(cfg: CampaignConfig, cases: list[dict[str, Any]], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = [r for r in cases if "error" not in r]  # an engine error is no case
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    for c in cfg.controllers:
        total = sum(1 for r in cases if r["controller"] == c)
        v = np.sort([r["rmse_m"] for r in cases if r["controller"] == c and r["ok"]])
        if len(v):  # over all cases: a curve that stops short of 1 has failures
            ax.step(v, np.arange(1, len(v) + 1) / total, where="post", label=c)
    ax.set(xscale="log", xlabel="RMSE [m]", ylabel="fraction of cases", title="CDF of RMSE")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.savefig(out / "cdf_rmse.png", dpi=110)
    plt.close(fig)
    names = [n for n, d in cfg.dispersions.items() if d.dist != "fixed"]
    if not names:
        return
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False,
                             constrained_layout=True)
    for ax, name in zip(axes.ravel(), names):
        for c in cfg.controllers:
            pts = [(r["params"][name], r["rmse_m"]) for r in cases
                   if r["controller"] == c and r["ok"]]
            if pts:
                ax.scatter(*zip(*pts), s=6, alpha=0.5, label=c)
        ax.set(xlabel=name, ylabel="RMSE [m]", yscale="log")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle("RMSE against each dispersed parameter")
    fig.savefig(out / "rmse_vs_params.png", dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.6 * rows), squeeze=False,
                             constrained_layout=True)
    for ax, name in zip(axes.ravel(), names):
        for k, c in enumerate(cfg.controllers):
            rs = [r for r in cases if r["controller"] == c]
            ax.scatter([r["params"][name] for r in rs], np.full(len(rs), k), s=5, color="0.7")
            bad = [r["params"][name] for r in rs if not r["ok"]]
            ax.scatter(bad, np.full(len(bad), k), s=14, color="tab:red", marker="x")
        ax.set(xlabel=name, yticks=range(len(cfg.controllers)),
               yticklabels=list(cfg.controllers))
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle("Where the failures lie (red: failed; grey: all cases)")
    fig.savefig(out / "failures.png", dpi=100)
    plt.close(fig)
