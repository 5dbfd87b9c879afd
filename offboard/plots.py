"""Figures in the spirit of the paper's Figs. 3-7 (matplotlib, no display needed).

Red dotted lines are references and blue lines the flown trajectory, as in the paper.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from quadmodel import state as S  # noqa: E402

FloatArray = NDArray[np.float64]
_REF = dict(color="tab:red", linestyle=":", linewidth=1.6, label="reference")
_ACT = dict(color="tab:blue", linewidth=1.0, label="flown")


def tracking_figure(path: Path, title: str, t_s: FloatArray, x: FloatArray,
                    x_ref: FloatArray) -> Path:
    """3-D and 2-D trajectory beside x, y, z, psi against their references (Figs. 3-6)."""
    fig = plt.figure(figsize=(13, 7), constrained_layout=True)
    grid = fig.add_gridspec(4, 3)
    ax3 = fig.add_subplot(grid[0:2, 0], projection="3d")
    ax3.plot(x_ref[:, S.X], x_ref[:, S.Y], x_ref[:, S.Z], **_REF)
    ax3.plot(x[:, S.X], x[:, S.Y], x[:, S.Z], **_ACT)
    ax3.set(xlabel="x east [m]", ylabel="y north [m]", zlabel="z up [m]", title="3-D")
    ax2 = fig.add_subplot(grid[2:4, 0])
    ax2.plot(x_ref[:, S.X], x_ref[:, S.Y], **_REF)
    ax2.plot(x[:, S.X], x[:, S.Y], **_ACT)
    ax2.set(xlabel="x east [m]", ylabel="y north [m]", title="2-D (top view)", aspect="equal")
    ax2.legend(loc="best", fontsize=8)
    for row, (idx, label) in enumerate(((S.X, "x [m]"), (S.Y, "y [m]"), (S.Z, "z [m]"),
                                        (S.PSI, "psi [rad]"))):
        ax = fig.add_subplot(grid[row, 1:])
        ax.plot(t_s, x_ref[:, idx], **_REF)
        ax.plot(t_s, x[:, idx], **_ACT)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if row == 3:
            ax.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def inputs_figure(path: Path, title: str, runs: Mapping[str, tuple[FloatArray, FloatArray]],
                  labels: tuple[str, ...] = ("u1 [m/s^2]", "u2 [rad/s^2]", "u3 [rad/s^2]",
                                             "u4 [rad/s^2]")) -> Path:
    """Control inputs of several runs, one column per run (Fig. 7: discrete vs continuous)."""
    fig, axes = plt.subplots(4, len(runs), figsize=(6 * len(runs), 8), sharex=True,
                             squeeze=False, constrained_layout=True)
    for col, (name, (t_s, u)) in enumerate(runs.items()):
        for row in range(4):
            ax = axes[row, col]
            ax.plot(t_s, u[:, row], color="tab:blue", linewidth=0.8)
            ax.set_ylabel(labels[row])
            ax.grid(alpha=0.3)
        axes[0, col].set_title(name)
        axes[3, col].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def error_figure(path: Path, title: str, runs: Mapping[str, tuple[FloatArray, FloatArray]]) -> Path:
    """Tracking errors (x, y, z, psi) of several runs overlaid."""
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True, constrained_layout=True)
    for name, (t_s, e) in runs.items():
        for row, ax in enumerate(axes):
            ax.plot(t_s, e[:, row], linewidth=0.9, label=name)
    for ax, label in zip(axes, ("x error [m]", "y error [m]", "z error [m]", "psi error [rad]")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def identify_figure(path: Path, ident: Any) -> Path:
    """Measured against model for each identified axis (offboard identify)."""
    rows = [(f"{a} [deg]", f.trace, math.degrees(1.0), f"VAF {100 * f.vaf:.1f} %")
            for a, f in ident.axes.items()]
    rows.append(("vertical acceleration [m/s^2]", ident.thrust.trace, 1.0,
                 f"VAF {100 * ident.thrust.vaf:.1f} %"))
    rows.append(("east acceleration [m/s^2]", ident.drag_xy.trace, 1.0,
                 f"VAF {100 * ident.drag_xy.vaf:.1f} %"))
    fig, axes = plt.subplots(len(rows), 1, figsize=(12, 2.2 * len(rows)), constrained_layout=True)
    for ax, (label, (t, y, y_model), k, note) in zip(axes, rows):
        order = np.argsort(t, kind="stable")
        ax.plot(t[order], k * y[order], color="tab:blue", linewidth=0.8, label="measured")
        ax.plot(t[order], k * y_model[order], color="tab:red", linestyle=":", linewidth=1.2,
                label="model")
        ax.set(ylabel=label, title=note)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set(xlabel="autopilot time [s]")
    fig.suptitle("offboard identify: measured against the identified model")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
