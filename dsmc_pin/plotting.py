"""Figures from finished results (matplotlib, Agg backend; never called inside a simulation).

* :func:`plot_result`: tracking, error, torque, estimates and sliding variables of one run.
* :func:`plot_paper_figures`: the paper's Figures 2–5 (joint tracking without and with
  faults) for several controllers, plus error / torque / k̂ comparisons.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["plot_result", "plot_paper_figures", "true_effectiveness"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def true_effectiveness(result) -> np.ndarray:
    """The true multiplicative fault factor K(t) (T, n) rebuilt from the result's faults."""
    from .faults import FaultBank, fault_from_dict

    bank = FaultBank([[fault_from_dict(d) for d in result.meta.get("faults", [])]], result.n)
    return np.stack([bank.effectiveness(float(t))[0] for t in result.t])


def _mark_faults(ax, result):
    for joint, onset, label in result.fault_onsets():
        ax.axvline(onset, color="tab:red", lw=0.8, ls="--", alpha=0.7)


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


def plot_result(result, out_dir=None, prefix: str = "", show_sliding: bool = True) -> dict:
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
    thr = result.meta.get("metrics_threshold", 0.01)
    axes[1].axhline(thr, color="gray", lw=0.8, ls=":")
    for ax in axes:
        _mark_faults(ax, result)
    axes[0].set_ylabel("e = q − q_d [rad]")
    axes[1].set_ylabel("|e| [rad]")
    axes[1].set_xlabel("t [s]")
    axes[0].legend(fontsize=8)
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
            fig, axes = plt.subplots(len(keys), 1, figsize=(8, 2.2 * len(keys) + 1), sharex=True, squeeze=False)
            for ax, k in zip(axes[:, 0], keys):
                for i in range(n):
                    ax.plot(t, result.sliding[k][:, i], lw=0.8, label=names[i])
                _mark_faults(ax, result)
                ax.set_ylabel(k)
            axes[0, 0].legend(fontsize=8)
            axes[-1, 0].set_xlabel("t [s]")
            fig.suptitle(f"Sliding variables {title}")
            figs["sliding"] = fig
    return _save(figs, out_dir, prefix)


def _save(figs: dict, out_dir, prefix: str) -> dict:
    if out_dir is None:
        return figs
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, fig in figs.items():
        p = out / f"{prefix}{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths[name] = p
    return paths


def plot_paper_figures(fault_free: Mapping[str, object], faulty: Mapping[str, object], out_dir) -> dict:
    """Figures 2–5 of the paper for every controller, plus comparison plots.

    ``fault_free`` and ``faulty`` map controller names to results of the paper's
    experiment without and with the actuator faults.
    """
    plt = _plt()
    figs = {}
    for fig_no, (label, runs, joint) in enumerate(
            [("fault-free", fault_free, 0), ("fault-free", fault_free, 1), ("faulty", faulty, 0), ("faulty", faulty, 1)],
            start=2):
        fig, ax = plt.subplots(figsize=(8, 3.4))
        ref_drawn = False
        for name, r in runs.items():
            if not ref_drawn:
                ax.plot(r.t, r.q_ref[:, joint], "k--", lw=1.2, label="desired")
                ref_drawn = True
            ax.plot(r.t, r.q[:, joint], lw=1, label=name)
            if label == "faulty":
                _mark_faults(ax, r)
        ax.set_ylim(-2.5, 2.5)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"q{joint + 1} [rad]")
        ax.set_title(f"Figure {fig_no}: {label} joint-{joint + 1} trajectory tracking")
        ax.legend(fontsize=7, ncol=3, loc="lower right")
        figs[f"fig{fig_no}_{label}_joint{joint + 1}"] = fig

    for label, runs in (("fault-free", fault_free), ("faulty", faulty)):
        fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
        for name, r in runs.items():
            for j in range(2):
                axes[j].semilogy(r.t, np.maximum(np.abs(r.error[:, j]), 1e-9), lw=0.8, label=name)
        for j in range(2):
            axes[j].axhline(0.01, color="gray", lw=0.8, ls=":")
            axes[j].set_ylabel(f"|e{j + 1}| [rad]")
            axes[j].set_ylim(1e-7, 1e2)
        axes[1].set_xlabel("t [s]")
        axes[0].legend(fontsize=7, ncol=3)
        fig.suptitle(f"Tracking error, {label}, all controllers")
        figs[f"errors_{label}"] = fig

        fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
        for name, r in runs.items():
            for j in range(2):
                axes[j].plot(r.t, r.tau_cmd[:, j], lw=0.7, label=name)
        for j in range(2):
            axes[j].set_ylabel(f"u{j + 1} [N·m]")
            axes[j].set_ylim(-150, 150)
        axes[1].set_xlabel("t [s]")
        axes[0].legend(fontsize=7, ncol=3)
        fig.suptitle(f"Commanded torque, {label}, all controllers (clipped to ±150 N·m)")
        figs[f"torques_{label}"] = fig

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
            axes[j].set_ylabel(f"k̂{j + 1}")
            axes[j].set_ylim(-0.2, 1.4)
        axes[1].set_xlabel("t [s]")
        axes[0].legend(fontsize=7)
        fig.suptitle("Fault-factor estimates, faulty run")
        figs["k_hat_faulty"] = fig
    return _save(figs, out_dir, "")
