"""The summary of a finished campaign: a printed table, plots, and the worst cases.

* The table has one line per fault type (or one line, ``all``, without a ``[fault]``)
  and one per value of every other categorical axis (e.g. ``controller.name``):
  scenarios, ok / diverged / error, the success rate, median and max of the varied
  fault's peak error (rad) and recovery time (s), and how many never recovered.  A
  scenario *succeeds* only if it recovered: it did not diverge (nor raise) and every
  fault's recovery time is not null (:func:`~.store.succeeded`); a stuck joint that
  never comes back below the threshold is a failure, however small its error.
* Warnings (fault onsets inside the start-up window ``t < metrics.steady_from``) are
  printed and written at the top of the summary.
* Plots (``plots/``): recovery time and peak error against the fault factor and the
  onset time (where those are axes), and per fault type the shares of scenarios that
  recovered (success), never recovered, diverged or raised.
* Worst cases: diverged scenarios first (earliest divergence first), then those that
  never recovered, then the largest ``worst_by`` (default ``fault_peak_error``, or
  ``rms_error_max`` without a fault).  Each is written as a scenario file
  ``worst/<key>.toml`` with the command that re-runs it alone.  Scenarios that raised
  (outcome ``error``) are listed separately with their messages.
* ``output.save_trajectories`` (indices and ``"worst:N"``) re-simulates those scenarios
  alone with recording on and saves ``trajectories/<index>-<key>.npz``.
"""

from __future__ import annotations

import math
import os
import shlex
import statistics
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from ..atomic import atomic_write, atomic_write_text
from .spec import rebase_paths
from .store import table_records

__all__ = ["Summary", "summarize", "worst_cases", "write_scenario_file"]


@dataclass
class Summary:
    text: str
    worst: list = field(default_factory=list)        # [(PlannedScenario, row, toml path, command)]
    errors: list = field(default_factory=list)       # [(PlannedScenario, message)]
    plots: list = field(default_factory=list)        # paths
    trajectories: list = field(default_factory=list)
    warnings: list = field(default_factory=list)     # [str]


def _num(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _median(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def _shown(planned) -> str:
    """A scenario's axis values for people: a joint index also by its URDF name."""
    parts = []
    for k, v in planned.params.items():
        if k == "fault.joint" and isinstance(v, int) and not isinstance(v, bool):
            names = planned.scenario.plant().joint_names
            parts.append(f"{k} = {v} ({names[v]})" if 0 <= v < len(names) else f"{k} = {v}")
        else:
            parts.append(f"{k} = {v}")
    return ", ".join(parts)


def _fmt(x, unit="") -> str:
    return "-" if x is None else f"{x:.3g}{unit}"


def _line(label: str, rows: list[dict]) -> list[str]:
    n = len(rows)
    ok = sum(r["outcome"] == "ok" for r in rows)
    div = sum(r["outcome"] == "diverged" for r in rows)
    err = sum(r["outcome"] == "error" for r in rows)
    peaks = [_num(r.get("fault_peak_error")) for r in rows if r["outcome"] == "ok"]
    peaks = [p for p in peaks if p is not None]
    recs = [_num(r.get("fault_recovery_time")) for r in rows if r["outcome"] == "ok"]
    recs = [x for x in recs if x is not None]
    never = sum(1 for r in rows if r["outcome"] == "ok" and r.get("fault_recovered") is False)
    success = sum(r.get("success") is True for r in rows)
    return [label, str(n), str(ok), str(div), str(err), f"{100.0 * success / n:.0f}%" if n else "-",
            _fmt(_median(peaks)), _fmt(max(peaks) if peaks else None),
            _fmt(_median(recs)), _fmt(max(recs) if recs else None), str(never)]


def _table(lines: list[list[str]]) -> str:
    head = ["", "scenarios", "ok", "diverged", "error", "success", "peak med", "peak max",
            "recov med", "recov max", "never rec."]
    widths = [max(len(r[i]) for r in [head] + lines) for i in range(len(head))]

    def fmt(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))

    return "\n".join([fmt(head)] + [fmt(r) for r in lines])


def _categorical_axes(campaign, rows) -> list[str]:
    out = []
    for c in campaign.columns:
        if c == "fault.type":
            continue
        vals = [r.get(c) for r in rows]
        if all(isinstance(v, str) for v in vals) and 1 < len(set(vals)) <= 12:
            out.append(c)
    return out


def worst_cases(rows: list[dict], by: str, n: int) -> list[dict]:
    """The ``n`` worst finished rows (not errors), worst first (see module doc)."""
    def rank(r):
        if r["outcome"] == "diverged":
            return (0, _num(r.get("diverged_time")) or 0.0, r["index"])
        if r.get("fault_recovered") is False:
            return (1, -(_num(r.get("fault_peak_error")) or 0.0), r["index"])
        v = _num(r.get(by))
        return (2, -v if v is not None else math.inf, r["index"])

    return sorted((r for r in rows if r["outcome"] != "error"), key=rank)[:n]


def write_scenario_file(planned, campaign, path: Path, header: str = "") -> Path:
    """The scenario of ``planned`` as a stand-alone scenario TOML file (paths made absolute)."""
    spec = rebase_paths(planned.spec, campaign.base_dir)
    text = "".join(f"# {line}\n" for line in header.splitlines()) + tomli_w.dumps(spec)
    return atomic_write_text(path, text)


def _save_figure(fig, path: Path) -> Path:
    return atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110))


def _plots(campaign, rows: list[dict], out: Path) -> list[Path]:
    from matplotlib.figure import Figure  # no pyplot: no global state, any backend

    paths = []
    cols = set(campaign.columns)
    xs = [c for c in ("fault.factor", "fault.onset") if c in cols]
    ok = [r for r in rows if r["outcome"] == "ok"]
    if xs and ok:
        fig = Figure(figsize=(5 * len(xs), 7.5), layout="constrained")
        axes = fig.subplots(2, len(xs), squeeze=False)
        kinds = sorted({r.get("fault.type") for r in ok}, key=str)
        for j, xcol in enumerate(xs):
            for i, (ycol, ylabel) in enumerate((("fault_recovery_time", "recovery time [s]"),
                                                ("fault_peak_error", "peak error [rad]"))):
                ax = axes[i, j]
                for kind in kinds:
                    pts = [(r.get(xcol), _num(r.get(ycol))) for r in ok if r.get("fault.type") == kind
                           and isinstance(r.get(xcol), (int, float))]
                    good = [(x, y) for x, y in pts if y is not None]
                    if good:
                        ax.scatter(*zip(*good, strict=True), s=14, alpha=0.7, label=str(kind))
                    if ycol == "fault_recovery_time":
                        never = [x for x, y in pts if y is None]
                        if never:
                            top = max([y for _, y in good], default=1.0) * 1.08 or 1.0
                            ax.scatter(never, [top] * len(never), marker="x", color="k", s=18,
                                       label=f"{kind}: never recovered")
                ax.set_xlabel(xcol.replace("fault.", "fault ") + (" [s]" if xcol == "fault.onset" else ""))
                ax.set_ylabel(ylabel)
                ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        fig.suptitle(f"{campaign.name}: the varied fault (ok scenarios)")
        paths.append(_save_figure(fig, out / "fault_metrics.png"))
    group = "fault.type" if "fault.type" in cols else None
    labels = sorted({str(r.get(group)) for r in rows}) if group else ["all"]
    fig = Figure(figsize=(max(4.0, 1.1 * len(labels) + 2) + 1.8, 3.6), layout="constrained")
    ax = fig.subplots()
    bottom = [0.0] * len(labels)
    # Success is recovery: an ok run whose fault never recovered is a failure of its own colour.
    shares = (("recovered (success)", "tab:green", lambda r: r.get("success") is True),
             ("never recovered", "tab:orange", lambda r: r["outcome"] == "ok" and r.get("success") is not True),
             ("diverged", "tab:red", lambda r: r["outcome"] == "diverged"),
             ("error", "tab:gray", lambda r: r["outcome"] == "error"))
    for label, color, test in shares:
        share = []
        for lab in labels:
            sel = [r for r in rows if group is None or str(r.get(group)) == lab]
            share.append(sum(bool(test(r)) for r in sel) / len(sel) if sel else 0.0)
        ax.bar(labels, share, bottom=bottom, color=color, label=label)
        bottom = [b + s for b, s in zip(bottom, share, strict=True)]
    ax.set_ylabel("share of scenarios")
    ax.set_ylim(0, 1)
    ax.set_title(f"{campaign.name}: outcome per fault type" if group else f"{campaign.name}: outcomes")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))   # beside the bars, never over them
    paths.append(_save_figure(fig, out / "success_rate.png"))
    return paths


def _save_trajectories(campaign, planned, done, rows, worst_rows, out: Path, stream) -> list[Path]:
    wanted: list[int] = []
    for item in campaign.output.get("save_trajectories", []):
        if isinstance(item, str):
            wanted += [r["index"] for r in worst_rows[:int(item[6:])]]
        elif item < len(planned):
            wanted.append(item)
        else:
            print(f"save_trajectories: no scenario {item} (the campaign has {len(planned)})", file=stream)
    paths = []
    for index in dict.fromkeys(wanted):
        p = planned[index]
        row = done.get(p.key)
        if row is None or row["outcome"] == "error":
            continue
        path = out / "trajectories" / f"{p.index:05d}-{p.key}.npz"
        if not path.exists():
            p.scenario.run().save(path)   # alone, recorded: same scenario, possibly other ULPs than in its batch
        paths.append(path)
    if paths:
        print(f"trajectories of {len(paths)} scenarios in {out / 'trajectories'}", file=stream)
    return paths


def summarize(campaign, planned, done: Mapping[str, Mapping], out_dir: str | os.PathLike, *,
              plots: bool | None = None, stream=None) -> Summary:
    """Print and write (``summary.txt``, ``plots/``, ``worst/``) the summary of a campaign."""
    stream = stream or sys.stdout
    out = Path(out_dir)
    rows = table_records(campaign, planned, done)
    by_index = {p.index: p for p in planned}
    warnings = campaign.startup_warnings()
    lines = []
    if "fault.type" in campaign.columns:
        for kind in sorted({r["fault.type"] for r in rows}, key=str):
            lines.append(_line(f"fault.type = {kind}", [r for r in rows if r["fault.type"] == kind]))
    for col in _categorical_axes(campaign, rows):
        for v in sorted({r[col] for r in rows}):
            lines.append(_line(f"{col} = {v}", [r for r in rows if r[col] == v]))
    lines.append(_line("all", rows))
    parts = [f"warning: {w}" for w in warnings]
    parts += [f"campaign {campaign.name!r}: {len(rows)} of {len(planned)} scenarios", _table(lines),
              ("success: did not diverge and every fault recovered (its error back below metrics.threshold "
               "for good); peak: the varied fault's peak |e| (rad); recov: its recovery time (s); "
               "peak and recov over ok scenarios")]

    by = campaign.output.get("worst_by") or ("fault_peak_error" if campaign.fault is not None else "rms_error_max")
    n_worst = int(campaign.output.get("worst", 5))
    wanted_worst = max([n_worst] + [int(i[6:]) for i in campaign.output.get("save_trajectories", [])
                                    if isinstance(i, str)])
    ranked = worst_cases(rows, by, wanted_worst)
    worst = []
    if n_worst and ranked:
        parts.append(f"\nworst {min(n_worst, len(ranked))} (diverged, then never recovered, then largest {by}); "
                     "re-run one alone with the command shown:")
        for r in ranked[:n_worst]:
            p = by_index[r["index"]]
            path = out / "worst" / f"{p.key}.toml"
            cmd = f"dsmc-pin simulate {shlex.quote(str(path))} --out {shlex.quote(str(out / 'worst' / p.key))}"
            shown = _shown(p)
            never = ", never recovered" if r.get("fault_recovered") is False else ""
            what = r["message"] if r["outcome"] == "diverged" else f"{by} = {_fmt(_num(r.get(by)))}{never}"
            write_scenario_file(p, campaign, path, header=f"scenario {p.index} of campaign {campaign.name!r} "
                                f"({shown})\n{what}\nre-run alone: {cmd}")
            worst.append((p, r, path, cmd))
            parts.append(f"  #{p.index} [{r['outcome']}] {shown or 'base'}: {what}\n    {cmd}")
    errors = [(by_index[r["index"]], r["message"]) for r in rows if r["outcome"] == "error"]
    if errors:
        parts.append(f"\n{len(errors)} scenarios raised errors:")
        parts += [f"  #{p.index} {p.key}: {msg}" for p, msg in errors[:20]]
        if len(errors) > 20:
            parts.append(f"  ... and {len(errors) - 20} more (outcome = error in results.csv)")
    text = "\n".join(parts)
    print(text, file=stream, flush=True)
    atomic_write_text(out / "summary.txt", text + "\n")
    plot_paths = []
    if plots if plots is not None else campaign.output.get("plots", True):
        (out / "plots").mkdir(parents=True, exist_ok=True)
        plot_paths = _plots(campaign, rows, out / "plots")
        print(f"wrote {len(plot_paths)} plots to {out / 'plots'}", file=stream)
    traj = _save_trajectories(campaign, planned, done, rows, ranked, out, stream)
    return Summary(text, worst, errors, plot_paths, traj, warnings)
