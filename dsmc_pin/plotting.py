"""Figures from finished results (matplotlib, Agg backend; never called inside a simulation).

* :func:`plot_result`: tracking, error, torque, estimates and sliding variables of one run.
* :func:`plot_paper_figures`: the paper's Figures 2–5 (joint tracking without and with
  faults) for several controllers, plus error / torque / k̂ comparisons.

Every figure is written atomically (:func:`dsmc_pin.atomic.atomic_write`).  Fault onsets
are dashed red lines with a legend entry naming the joint; joints are named by their
URDF joint names.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .results import SimulationResult

__all__ = ["plot_result", "plot_paper_figures", "true_effectiveness", "error_threshold", "CHATTERING"]

#: Controllers whose torque chatters at the switching rate (±150 N·m on the paper's run):
#: drawn in their own panel so that they do not hide the others.
CHATTERING = ("smc-sign",)
#: Sliding variables: unit, and the time (s) from which the y range is fitted (the
#: start-up transient from e(0) = 0.5 rad is orders of magnitude larger).
_SLIDING = {"s": ("s = ė + Λe", "rad/s"), "sigma": ("σ = q̈ − a_r", "rad/s²"), "z": ("z", "rad/s²")}


def _plt():
    """pyplot, imported when a plot is drawn; the user's backend is left as it is (on a
    machine without a display matplotlib picks Agg itself), and every figure this module
    saves is closed."""
    import matplotlib.pyplot as plt

    return plt


def true_effectiveness(result) -> np.ndarray:
    """The true multiplicative fault factor K(t) (T, n) rebuilt from the result's faults."""
    from .faults import FaultBank, fault_from_dict

    bank = FaultBank([[fault_from_dict(d) for d in result.meta.get("faults", [])]], result.n)
    return np.stack([bank.effectiveness(float(t))[0] for t in result.t])


def error_threshold(result) -> float:
    """The error band (rad) of the run's metrics: ``meta['metrics_threshold']`` (written by the
    simulator), else ``[metrics] threshold`` of its scenario, else the default 0.01."""
    from .metrics import MetricsConfig

    meta = result.meta
    if isinstance(meta.get("metrics_threshold"), (int, float)):
        return float(meta["metrics_threshold"])
    for cfg in (meta.get("metrics_config"), (meta.get("scenario") or {}).get("metrics")):
        if isinstance(cfg, dict) and isinstance(cfg.get("threshold"), (int, float)):
            return float(cfg["threshold"])
    return MetricsConfig().threshold


def _mark_faults(ax, result, legend: bool = True):
    """Dashed red onset lines, each with a legend entry ("fault joint2 at 25 s: ...")."""
    names = result.joint_names
    for joint, onset, _label in result.fault_onsets():
        who = names[joint] if 0 <= joint < len(names) else f"joint index {joint}"
        ax.axvline(onset, color="tab:red", lw=0.8, ls="--", alpha=0.7,
                   label=f"fault {who} at {onset:g} s" if legend else None)


def _per_joint(plt, result, title: str, unit: str, series):
    """One subplot per joint, each drawing every (T, n) array of ``series`` with its style."""
    n, t = result.n, result.t
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.8 * n + 1), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        for data, style in series:
            ax.plot(t, data[:, i], **style)
        _mark_faults(ax, result)
        ax.set_ylabel(f"{result.joint_names[i]} [{unit}]")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def plot_result(result: SimulationResult, out_dir: str | os.PathLike | None = None, prefix: str = "",
                show_sliding: bool = True) -> dict[str, Any]:
    """Write (or return) the standard figures of one result; returns {name: Figure or path}."""
    plt = _plt()
    t, n = result.t, result.n
    names = result.joint_names
    title = f"{result.meta.get('scenario_name', '')} — {result.meta.get('controller', {}).get('name', '')}"
    figs = {}

    figs["tracking"] = _per_joint(plt, result, f"Tracking {title}", "rad",
                                  [(result.q_ref, dict(ls="--", color="k", lw=1, label="desired $q_d$")),
                                   (result.q, dict(lw=1.2, label="actual $q$"))])

    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i in range(n):
        axes[0].plot(t, result.error[:, i], lw=1, label=names[i])
        axes[1].semilogy(t, np.maximum(np.abs(result.error[:, i]), 1e-9), lw=0.8, label=names[i])
    thr = error_threshold(result)
    axes[1].axhline(thr, color="gray", lw=0.8, ls=":", label=f"threshold {thr:g} rad")
    for ax in axes:
        _mark_faults(ax, result)
    axes[0].set_ylabel("e = q − q_d [rad]")
    axes[1].set_ylabel("|e| [rad]")
    axes[1].set_xlabel("t [s]")
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    fig.suptitle(f"Tracking error {title}")
    figs["error"] = fig

    figs["torque"] = _per_joint(plt, result, f"Torque {title}", "N·m",
                                [(result.tau_cmd, dict(lw=1, label="commanded u")),
                                 (result.tau_applied, dict(lw=1, alpha=0.8, label="applied $u_f$"))])

    if "k_hat" in result.estimates:
        K = true_effectiveness(result)
        fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        for i in range(n):
            line, = axes[0].plot(t, result.estimates["k_hat"][:, i], lw=1.2, label=f"$\\hat k$ {names[i]}")
            axes[0].plot(t, K[:, i], "--", color=line.get_color(), lw=0.8, label=f"true k {names[i]}")
            if "d_hat" in result.estimates:
                line, = axes[1].plot(t, result.estimates["d_hat"][:, i], lw=1, label=f"$\\hat u_d$ {names[i]}")
                axes[1].plot(t, result.disturbance[:, i], "--", color=line.get_color(), lw=0.8,
                             label=f"true $u_d$ {names[i]}")
        for ax in axes:
            _mark_faults(ax, result)
        axes[0].set_ylabel("fault factor")
        axes[1].set_ylabel("disturbance [N·m]")
        axes[1].set_xlabel("t [s]")
        axes[0].legend(fontsize=7, ncol=2)
        axes[1].legend(fontsize=7, ncol=2)
        fig.suptitle(f"Estimates {title}")
        figs["estimates"] = fig

    if show_sliding and result.sliding:
        keys = [k for k in ("s", "sigma") if k in result.sliding]
        if keys:
            figs["sliding"] = _sliding_figure(plt, result, keys, title)
    return _save(figs, out_dir, prefix)


def _sliding_figure(plt, result, keys, title, settle: float = 2.0):
    """Sliding variables with units; the y range is fitted to t >= ``settle`` s (the
    metrics' steady window start) so that the start-up transient does not hide the
    steady state; the clipped transient is said in the title."""
    t, names = result.t, result.joint_names
    printed = (result.meta.get("controller") or {}).get("name") == "paper-printed"
    fig, axes = plt.subplots(len(keys), 1, figsize=(8, 2.2 * len(keys) + 1), sharex=True, squeeze=False)
    clipped = False
    for ax, k in zip(axes[:, 0], keys, strict=True):
        data = result.sliding[k]
        for i in range(result.n):
            ax.plot(t, data[:, i], lw=0.8, label=names[i])
        _mark_faults(ax, result, legend=ax is axes[0, 0])
        late = t >= settle
        if late.any() and late.sum() < t.size:
            lo, hi = float(data[late].min()), float(data[late].max())
            pad = 0.1 * (hi - lo) or max(abs(hi), 1e-9) * 0.1
            if data.min() < lo - pad or data.max() > hi + pad:
                ax.set_ylim(lo - pad, hi + pad)
                clipped = True
        sym, unit = _SLIDING.get(k, (k, ""))
        if printed and k == "s":
            sym, unit = "s = L ė + P u (eq. 4)", "mixed"
        ax.set_ylabel(f"{sym} [{unit}]" if unit else sym)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    note = f" (y range fitted to t ≥ {settle:g} s; start-up transient clipped)" if clipped else ""
    fig.suptitle(f"Sliding variables {title}{note}", fontsize=10 if note else None)
    return fig


def _save(figs: dict, out_dir, prefix: str) -> dict:
    if out_dir is None:
        return figs
    from .atomic import atomic_write

    plt = _plt()
    out = Path(out_dir)
    paths = {}
    for name, fig in figs.items():
        p = out / f"{prefix}{name}.png"
        fig.tight_layout()
        try:
            paths[name] = atomic_write(p, _png_writer(fig))
        finally:
            plt.close(fig)
    return paths


def _png_writer(fig):
    """A writer for :func:`~dsmc_pin.atomic.atomic_write`: ``fig`` as a PNG at 110 dpi."""
    def write(fh: IO[bytes]) -> None:
        fig.savefig(fh, format="png", dpi=110)
    return write


def plot_paper_figures(fault_free: Mapping[str, SimulationResult], faulty: Mapping[str, SimulationResult],
                       out_dir) -> dict:
    """Figures 2–5 of the paper for every controller, plus comparison plots.

    ``fault_free`` and ``faulty`` map controller names to results of the paper's
    experiment without and with the actuator faults.
    """
    plt = _plt()
    figs = {}
    for fig_no, (label, runs, joint) in enumerate(
            [("fault-free", fault_free, 0), ("fault-free", fault_free, 1),
             ("faulty", faulty, 0), ("faulty", faulty, 1)],
            start=2):
        fig, ax = plt.subplots(figsize=(8, 3.4))
        ref_drawn = False
        for name, r in runs.items():
            if not ref_drawn:
                ax.plot(r.t, r.q_ref[:, joint], "k--", lw=1.2, label="desired")
                ref_drawn = True
            ax.plot(r.t, r.q[:, joint], lw=1, label=name)
        if label == "faulty" and runs:
            _mark_faults(ax, max(runs.values(), key=lambda x: x.t.size))   # once, from the longest run
        ax.set_ylim(-2.5, 2.5)
        ax.set_xlabel("t [s]")
        jname = next(iter(runs.values())).joint_names[joint] if runs else f"joint{joint + 1}"
        ax.set_ylabel(f"q of {jname} [rad]")
        ax.set_title(f"Figure {fig_no}: {label} {jname} trajectory tracking")
        ax.legend(fontsize=7, ncol=3, loc="lower right")
        figs[f"fig{fig_no}_{label}_joint{joint + 1}"] = fig

    for label, runs in (("fault-free", fault_free), ("faulty", faulty)):
        fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
        for name, r in runs.items():
            for j in range(2):
                axes[j].semilogy(r.t, np.maximum(np.abs(r.error[:, j]), 1e-9), lw=0.8, label=name)
        thr = error_threshold(next(iter(runs.values()))) if runs else 0.01
        for j in range(2):
            axes[j].axhline(thr, color="gray", lw=0.8, ls=":", label=f"threshold {thr:g} rad" if j == 0 else None)
            axes[j].set_ylabel(f"|e| {_joint_name(runs, j)} [rad]")
            axes[j].set_ylim(1e-7, 1e2)
        axes[1].set_xlabel("t [s]")
        axes[0].legend(fontsize=7, ncol=3)
        fig.suptitle(f"Tracking error, {label}, all controllers")
        figs[f"errors_{label}"] = fig

        figs[f"torques_{label}"] = _torque_comparison(plt, runs, label)

    est = {name: r for name, r in faulty.items() if "k_hat" in r.estimates}
    if est:
        fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        for name, r in est.items():
            for j in range(2):
                axes[j].plot(r.t, r.estimates["k_hat"][:, j], lw=1, label=name)
        longest = max(est.values(), key=lambda x: x.t.size)   # a diverged run stops early
        K = true_effectiveness(longest)
        for j in range(2):
            axes[j].plot(longest.t, K[:, j], "k--", lw=1, label="true k")
            axes[j].set_ylabel(f"k̂ {longest.joint_names[j]}")
            axes[j].set_ylim(-0.2, 1.4)
        axes[1].set_xlabel("t [s]")
        axes[0].legend(fontsize=7)
        fig.suptitle("Fault-factor estimates, faulty run")
        figs["k_hat_faulty"] = fig
    return _save(figs, out_dir, "")


def _joint_name(runs: Mapping[str, SimulationResult], j: int) -> str:
    return next(iter(runs.values())).joint_names[j] if runs else f"joint{j + 1}"


def _torque_comparison(plt, runs: Mapping[str, SimulationResult], label: str):
    """Commanded torques of every controller, one row per joint; the chattering ones
    (:data:`CHATTERING`) in a column of their own, on their own scale."""
    smooth = {k: r for k, r in runs.items() if k not in CHATTERING}
    chatter = {k: r for k, r in runs.items() if k in CHATTERING}
    cols = [c for c in (smooth, chatter) if c]
    fig, axes = plt.subplots(2, len(cols), figsize=(8 if len(cols) == 1 else 12, 5.5), sharex=True, squeeze=False)
    for c, group in enumerate(cols):
        for name, r in group.items():
            for j in range(2):
                axes[j, c].plot(r.t, r.tau_cmd[:, j], lw=0.7 if group is smooth else 0.3, label=name)
        some = next(iter(group.values()))
        for j in range(2):
            _mark_faults(axes[j, c], some, legend=j == 0)
            axes[j, c].set_ylabel(f"u {_joint_name(runs, j)} [N·m]")
            if group is smooth:
                # The start-up transient (e(0) = 0.5 rad) reaches > 150 N·m: fit the range after it.
                # Diverged runs are left to leave the range (their torques grow without bound).
                late = [np.abs(r.tau_cmd[r.t >= 0.5, j]) for r in group.values()
                        if np.any(r.t >= 0.5) and not r.diverged]
                top = max((float(x.max()) for x in late if x.size), default=0.0)
                if top > 0:
                    axes[j, c].set_ylim(-1.15 * top, 1.15 * top)
        axes[0, c].set_title("chattering (own scale)" if group is chatter else
                             "smooth controllers (range fitted to t ≥ 0.5 s)", fontsize=9)
        axes[-1, c].set_xlabel("t [s]")
        axes[0, c].legend(fontsize=7, ncol=2)
    fig.suptitle(f"Commanded torque, {label}, all controllers")
    return fig
