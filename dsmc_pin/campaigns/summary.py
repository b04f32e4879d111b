"""The summary of a finished campaign: printed tables, plots, and the worst cases.

* Success is the one strict rule of :mod:`dsmc_pin.verdict` (not diverged, no healthy
  joint abandoned, every joint still meant to be controlled within
  ``metrics.threshold`` over the final second; a joint is excluded only when its own
  fault, the same for every controller, makes it uncontrollable).
* The first table has one line per fault type (or one line, ``all``, without a
  ``[fault]``) and one per value of every other categorical axis (e.g.
  ``controller.name``): scenarios, ok / diverged / error, the success rate, median and
  max of the varied fault's peak error (rad) and recovery time (s), and how many never
  recovered.
* The statistics (:func:`statistics`): per controller, and per controller and fault
  type (the fault-free scenarios, fault type ``"none"``, first: each controller's
  baseline pass rate): scenarios n, successes, the success rate with its 95 % Wilson
  interval, diverged, healthy joints abandoned, the worst final error's median and
  95th percentile, the torque TV's median.  With a paired design (``pair``), for every
  two controllers on the samples both ran: wins, losses, ties and McNemar's exact
  p-value (:func:`mcnemar_exact`).  "All faults" leaves the fault-free samples out.
* Warnings (fault onsets inside the start-up window ``t < metrics.steady_from``) are
  printed and written at the top of the summary.
* Plots (``plots/``): recovery time and peak error against the fault factor and the
  onset time (where those are axes), and per fault type the shares of scenarios that
  succeeded (the strict rule), failed without diverging, diverged or raised.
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
import statistics as _stats
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from ..atomic import atomic_write, atomic_write_text
from .spec import rebase_paths
from .store import table_records

__all__ = ["Summary", "markdown_number", "markdown_percent", "markdown_table", "mcnemar_exact", "paired_table",
           "statistics", "success_table", "summarize", "value_labels", "verdict_frame", "wilson_interval",
           "worst_cases", "write_scenario_file"]

#: The normal quantile of a two-sided 95 % interval.
Z95 = 1.959963984540054
#: The label of the fault-free scenarios (fault type "none") in the statistics.
FAULT_FREE = "fault-free"


@dataclass
class Summary:
    text: str
    worst: list = field(default_factory=list)        # [(PlannedScenario, row, toml path, command)]
    errors: list = field(default_factory=list)       # [(PlannedScenario, message)]
    plots: list = field(default_factory=list)        # paths
    trajectories: list = field(default_factory=list)
    warnings: list = field(default_factory=list)     # [str]
    statistics: dict | None = None                   # statistics(): pandas tables


def _num(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _median(xs: list[float]) -> float | None:
    return _stats.median(xs) if xs else None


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


# ---------------------------------------------------------------------------- statistics
def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a proportion k / n (95 % for the default z):

        (p̂ + z²/2n ± z √(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n),   p̂ = k / n

    (E. B. Wilson, 1927); (nan, nan) for n = 0.  Unlike p̂ ± z√(p̂(1−p̂)/n) it stays in
    [0, 1] and is not empty at k = 0 or k = n."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_exact(b: int, c: int) -> float:
    """McNemar's exact test of a paired comparison: ``b`` samples where only the first
    succeeded, ``c`` where only the second did (the concordant ones do not count).
    Under "no difference" b ~ Binomial(b + c, 1/2); the two-sided p-value is

        p = min(1, 2 Σ_{i=0}^{min(b, c)} C(b + c, i) / 2^(b + c)),   1 when b + c = 0.

    Computed exactly with :func:`math.comb` (integers), so it needs no scipy."""
    m = b + c
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(b, c) + 1))
    return min(1.0, 2.0 * tail / 2 ** m)


def value_labels(values: list) -> list[str]:
    """A short label per axis value: a string as it is; a table with a ``name`` (a
    controller table) by its name, with its other keys when two tables share the
    name; anything else as compact JSON.  JSON text of a table (a CSV/Parquet cell) is
    read as the table."""
    import json

    def parse(v):
        if isinstance(v, str) and v.startswith("{"):
            try:
                return json.loads(v)
            except ValueError:
                return v
        return v

    vals = [parse(v) for v in values]
    names = [v.get("name") if isinstance(v, Mapping) and isinstance(v.get("name"), str) else None for v in vals]
    out = []
    for v, name in zip(vals, names, strict=True):
        if isinstance(v, str):
            out.append(v)
        elif name is not None:
            rest = {k: x for k, x in v.items() if k != "name"}
            same = {json.dumps(w, sort_keys=True) for w, n in zip(vals, names, strict=True) if n == name}
            out.append(name if len(same) == 1 or not rest
                       else f"{name} {json.dumps(rest, sort_keys=True, separators=(',', '='))}")
        else:
            out.append(json.dumps(v, sort_keys=True, separators=(",", ":")))
    return out


def _true(x) -> bool:
    """A table cell as a boolean: None and NaN (missing) are False; numpy scalars too."""
    return x is not None and x == x and bool(x)


def _controller_keys(campaign) -> list[str]:
    """The columns that say which controller ran: the paired axes, else a ``controller`` axis."""
    if campaign.pair:
        return list(campaign.pair)
    return ["controller"] if "controller" in campaign.columns else []


def verdict_frame(rows: list[dict], controller_keys: list[str], default_controller: str = "all"):
    """The table rows as a DataFrame for :func:`statistics`: ``sample`` (the pair id;
    the index when unpaired), ``controller`` (the label of the ``controller_keys``
    columns, :func:`value_labels`, joined by " / "; ``default_controller`` without
    them), ``fault`` (``fault.type``, "fault-free" for ``"none"``) and the verdict's
    columns."""
    import pandas as pd

    per_key = {k: value_labels([r.get(k) for r in rows]) for k in controller_keys}
    labels = [" / ".join(per_key[k][i] for k in controller_keys) if controller_keys else default_controller
              for i in range(len(rows))]
    faults = [FAULT_FREE if r.get("fault.type") == "none" else str(r.get("fault.type", "all")) for r in rows]
    return pd.DataFrame({
        "sample": [r.get("sample", r.get("index")) for r in rows],
        "controller": labels, "fault": faults,
        "outcome": [r.get("outcome") for r in rows],
        "success": [_true(r.get("success")) for r in rows],
        "diverged": [r.get("outcome") == "diverged" for r in rows],
        "healthy_abandoned": [_true(r.get("healthy_abandoned")) for r in rows],
        "worst_final_error": [_num(r.get("worst_final_error")) for r in rows],
        "torque_tv": [_num(r.get("torque_tv")) for r in rows],
    }).astype({"worst_final_error": float, "torque_tv": float})


def _quantile(x, q: float) -> float:
    x = x.dropna()
    return float(x.quantile(q)) if len(x) else math.nan


def _group_row(g) -> dict:
    n, k = len(g), int(g["success"].sum())
    lo, hi = wilson_interval(k, n)
    return {"n": n, "successes": k, "success_rate": k / n if n else math.nan, "ci95_low": lo, "ci95_high": hi,
            "diverged": int(g["diverged"].sum()), "healthy_abandoned": int(g["healthy_abandoned"].sum()),
            "worst_final_error_median": _quantile(g["worst_final_error"], 0.5),
            "worst_final_error_p95": _quantile(g["worst_final_error"], 0.95),
            "torque_tv_median": _quantile(g["torque_tv"], 0.5)}


def success_table(frame, by: list[str]):
    """Per group of ``by`` (e.g. ``["controller"]``, ``["controller", "fault"]``): n,
    successes, success_rate and its Wilson 95 % interval (ci95_low, ci95_high),
    diverged, healthy_abandoned (scenarios with one or more), worst_final_error
    median and p95 (rad; over the scenarios that reached the final window), torque_tv
    median (N·m/s).  Groups in order of first appearance."""
    import pandas as pd

    rows = []
    for key, g in frame.groupby(by, sort=False):
        key = key if isinstance(key, tuple) else (key,)
        rows.append({**dict(zip(by, key, strict=True)), **_group_row(g)})
    return pd.DataFrame(rows)


def paired_table(frame):
    """For every two controllers, on the samples both ran (the same ``sample``): n
    paired, wins (only the first succeeded), losses (only the second), ties (both or
    neither), the difference of success rates (first − second, on those samples) and
    McNemar's exact p-value."""
    import pandas as pd

    wide = frame.pivot_table(index="sample", columns="controller", values="success", aggfunc="first")
    order = list(dict.fromkeys(frame["controller"]))
    rows = []
    for i, a in enumerate(order):
        for b in order[i + 1:]:
            both = wide[[a, b]].dropna()
            sa, sb = both[a].astype(bool), both[b].astype(bool)
            wins, losses = int((sa & ~sb).sum()), int((~sa & sb).sum())
            n = len(both)
            rows.append({"first": a, "second": b, "n": n, "wins": wins, "losses": losses, "ties": n - wins - losses,
                         "difference": (wins - losses) / n if n else math.nan,
                         "mcnemar_p": mcnemar_exact(wins, losses)})
    return pd.DataFrame(rows)


def statistics(frame) -> dict:
    """The summary's statistics of a :func:`verdict_frame`: ``"overall"`` (per controller,
    all faults: the fault-free samples left out), ``"fault_free"`` (per controller, the
    fault-free samples), ``"by_fault"`` (per controller and fault type) and, when
    there are several controllers, ``"paired"`` (:func:`paired_table` over the faulted
    samples)."""
    faulted = frame[frame["fault"] != FAULT_FREE]
    out = {"overall": success_table(faulted, ["controller"]) if len(faulted) else None,
           "fault_free": success_table(frame[frame["fault"] == FAULT_FREE], ["controller"])
           if (frame["fault"] == FAULT_FREE).any() else None,
           "by_fault": success_table(frame, ["controller", "fault"])}
    out["paired"] = paired_table(faulted) if frame["controller"].nunique() > 1 and len(faulted) else None
    return out


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.0f}%"


def markdown_percent(x: float) -> str:
    """A rate as a README percentage ("31 %"), "–" for nan (the scripts' tables)."""
    return "–" if x != x else f"{100 * x:.0f} %"


def markdown_number(x) -> str:
    """A figure to 3 significant digits, "–" for None or nan (the scripts' tables)."""
    return "–" if x is None or x != x else f"{x:.3g}"


def markdown_table(head: list[str], rows: list[list[str]]) -> str:
    """A markdown table of string cells (the scripts' README-ready output)."""
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                     + ["| " + " | ".join(r) + " |" for r in rows])


def _stats_lines(table) -> list[list[str]]:
    keys = [c for c in ("controller", "fault") if c in table.columns]
    head = keys + ["n", "success", "95% CI", "diverged", "abandoned", "final |e| med", "p95", "TV med"]
    lines = [head]
    for _, r in table.iterrows():
        lines.append([str(r[k]) for k in keys] + [
            str(r["n"]), f"{r['successes']} ({_pct(r['success_rate'])})",
            f"{_pct(r['ci95_low'])}-{_pct(r['ci95_high'])}", str(r["diverged"]), str(r["healthy_abandoned"]),
            _fmt(_num(r["worst_final_error_median"])), _fmt(_num(r["worst_final_error_p95"])),
            _fmt(_num(r["torque_tv_median"]))])
    return lines


def _grid(lines: list[list[str]], left: int = 1) -> str:
    widths = [max(len(r[i]) for r in lines) for i in range(len(lines[0]))]
    return "\n".join("  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in
                               enumerate(zip(r, widths, strict=True))) for r in lines)


def _statistics_text(stats: dict) -> list[str]:
    parts = []
    if stats["overall"] is not None:
        parts += ["\nsuccess per controller, all faults (fault-free samples left out):",
                  _grid(_stats_lines(stats["overall"]))]
    if stats["fault_free"] is not None:
        parts += ["\nfault-free baseline per controller:", _grid(_stats_lines(stats["fault_free"]))]
    parts += ["\nper controller and fault type:", _grid(_stats_lines(stats["by_fault"]), left=2)]
    if stats["paired"] is not None:
        lines = [["first", "second", "paired n", "wins", "losses", "ties", "difference", "McNemar p"]]
        for _, r in stats["paired"].iterrows():
            lines.append([str(r["first"]), str(r["second"]), str(r["n"]), str(r["wins"]), str(r["losses"]),
                          str(r["ties"]), f"{100 * r['difference']:+.0f} pts" if r["n"] else "-",
                          f"{r['mcnemar_p']:.3g}"])
        parts += ["\npaired differences (same samples; wins: only the first succeeded):", _grid(lines, left=2)]
    parts.append("success: not diverged, no healthy joint abandoned, every joint still meant to be controlled "
                 "within metrics.threshold over the final second (dsmc_pin.verdict); 95% CI: Wilson; final |e|: "
                 "worst final-window error over the judged joints (rad); TV: torque total variation summed over "
                 "joints (N·m/s); McNemar p: exact, two-sided, on the discordant pairs")
    return parts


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
    # Success is the strict rule: a run that did not diverge but failed it has its own colour.
    shares = (("success", "tab:green", lambda r: r.get("success") is True),
             ("failed (not diverged)", "tab:orange", lambda r: r["outcome"] == "ok" and r.get("success") is not True),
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
              ("success: the strict rule (dsmc_pin.verdict); peak: the varied fault's peak |e| (rad); recov: its "
               "recovery time (s, back within metrics.threshold for good, for at least metrics.dwell); peak and "
               "recov over ok scenarios")]
    stats = None
    if rows:
        default = str(campaign.base.get("controller", {}).get("name", "dsmc"))
        stats = statistics(verdict_frame(rows, _controller_keys(campaign), default))
        parts += _statistics_text(stats)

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
    return Summary(text, worst, errors, plot_paths, traj, warnings, stats)
