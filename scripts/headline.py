"""The headline tables and figure from a finished paired campaign (``campaigns/headline.toml``).

Success is the strict rule of :mod:`dsmc_pin.verdict` (the campaign table's ``success``
column): not diverged, no healthy joint abandoned, every joint still meant to be
controlled within the threshold over the final second, a joint excluded only when its
own fault (the same for every controller) makes it uncontrollable.

Printed, and written to ``DIR/headline.md`` as README-ready markdown:

* per controller over all faults (the fault-free samples left out): n, successes, the
  success rate with its 95 % Wilson interval, diverged, healthy joints abandoned, the
  worst final error's median and 95th percentile, the torque TV's median;
* the fault-free row per controller (its baseline pass rate);
* per controller and fault type (free swing = loss with k = 0, partial loss, locked
  joint, stuck actuator, bias, intermittent, drift), with intervals;
* for every two controllers on the paired samples: wins, losses, ties, the difference
  of success rates and McNemar's exact p-value;

and ``DIR/headline.png``: success (with its interval) against the median torque TV per
controller, and success per fault type with its interval.

    dsmc-pin campaign campaigns/headline.toml --out results/headline
    python scripts/headline.py results/headline
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from dsmc_pin.atomic import atomic_write, atomic_write_text
from dsmc_pin.campaigns.summary import FAULT_FREE, paired_table, success_table, verdict_frame

#: Fault labels in the order the tables list them.
FAULT_ORDER = (FAULT_FREE, "free swing (loss, k = 0)", "partial loss", "locked joint", "stuck actuator", "bias",
               "intermittent", "drift")


def fault_label(row: dict) -> str:
    kind = row.get("fault.type")
    if kind == "none":
        return FAULT_FREE
    if kind == "loss":
        factor = row.get("fault.factor")
        return "free swing (loss, k = 0)" if factor is not None and float(factor) == 0.0 else "partial loss"
    return {"locked": "locked joint", "stuck": "stuck actuator"}.get(str(kind), str(kind))


def _pct(x: float) -> str:
    return "–" if x != x else f"{100 * x:.0f} %"


def _g(x: float) -> str:
    return "–" if x is None or x != x else f"{x:.3g}"


def _md(head: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                     + ["| " + " | ".join(r) + " |" for r in rows])


def _stats_rows(table, keys: list[str]) -> list[list[str]]:
    return [[str(r[k]) for k in keys] + [
        str(r["n"]), f"{r['successes']} ({_pct(r['success_rate'])})",
        f"{_pct(r['ci95_low'])} – {_pct(r['ci95_high'])}", str(r["diverged"]), str(r["healthy_abandoned"]),
        f"{_g(r['worst_final_error_median'])} / {_g(r['worst_final_error_p95'])}", _g(r["torque_tv_median"])]
        for _, r in table.iterrows()]


_HEAD = ["n", "success", "95 % CI (Wilson)", "diverged", "healthy joint abandoned",
         "worst final error median / p95 (rad)", "torque TV median (N·m/s)"]


def load_frame(out: Path):
    """The campaign folder's table as a :func:`~dsmc_pin.campaigns.summary.verdict_frame`,
    with the headline's fault labels, and the campaign identity (``campaign.json``)."""
    import pandas as pd

    identity = json.loads((out / "campaign.json").read_text(encoding="utf-8"))["identity"]
    table = pd.read_parquet(out / "results.parquet")
    rows = table.astype(object).where(table.notna(), None).to_dict("records")
    keys = list(identity.get("pair") or (["controller"] if "controller" in table.columns else []))
    default = str((identity.get("base") or {}).get("controller", {}).get("name", "dsmc"))
    frame = verdict_frame(rows, keys, default)
    frame["fault"] = [fault_label(r) for r in rows]
    return frame, identity, table


def _ordered(table, column: str, order: list[str]):
    rank = {v: i for i, v in enumerate(order)}
    return table.sort_values(column, key=lambda s: s.map(lambda v: rank.get(v, len(rank))), kind="stable")


def figure(overall, by_fault, controllers: list[str], path: Path) -> Path:
    """Success vs the median torque TV per controller; success per fault type with its interval."""
    import numpy as np
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13.5, 5.0), layout="constrained")
    ax, bx = fig.subplots(1, 2, width_ratios=[1, 2.2])
    for _, r in overall.iterrows():
        y = 100 * r["success_rate"]
        err = [[max(y - 100 * r["ci95_low"], 0.0)], [max(100 * r["ci95_high"] - y, 0.0)]]
        ax.errorbar(r["torque_tv_median"], y, yerr=err, fmt="o", capsize=3, label=r["controller"])
        ax.annotate(r["controller"], (r["torque_tv_median"], y), textcoords="offset points", xytext=(4, 4),
                    fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("torque total variation, median (N·m/s)")
    ax.set_ylabel("success, all faults (%), 95 % Wilson interval")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    faults = [f for f in FAULT_ORDER if f in set(by_fault["fault"])]
    width = 0.8 / max(1, len(controllers))
    x = np.arange(len(faults))
    for i, c in enumerate(controllers):
        sub = by_fault[by_fault["controller"] == c].set_index("fault")
        ys = [100 * sub.loc[f, "success_rate"] if f in sub.index else np.nan for f in faults]
        lo = [100 * sub.loc[f, "ci95_low"] if f in sub.index else np.nan for f in faults]
        hi = [100 * sub.loc[f, "ci95_high"] if f in sub.index else np.nan for f in faults]
        # clipped at 0: the Wilson bound equals the rate at 0 % and 100 %, up to rounding
        yerr = [[max(y - a, 0.0) for y, a in zip(ys, lo, strict=True)],
                [max(b - y, 0.0) for y, b in zip(ys, hi, strict=True)]]
        bx.bar(x + (i - (len(controllers) - 1) / 2) * width, ys, width, yerr=yerr, capsize=1.5, label=c,
               error_kw={"elinewidth": 0.7})
    bx.set_xticks(x, [f.replace(" (loss, k = 0)", "\n(k = 0)") for f in faults], fontsize=8)
    bx.set_ylabel("success (%), 95 % Wilson interval")
    bx.set_ylim(0, 105)
    bx.legend(fontsize=7, ncol=4, loc="upper right")
    bx.grid(alpha=0.3, axis="y")
    fig.suptitle("Paired headline: the strict rule, the same scenarios for every controller")
    return atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110))


def headline(out: Path) -> str:
    """The markdown text of the headline of the campaign folder ``out`` (and its figure)."""
    frame, identity, table = load_frame(out)
    controllers = list(dict.fromkeys(frame["controller"]))
    faulted = frame[frame["fault"] != FAULT_FREE]
    overall = success_table(faulted, ["controller"])
    free = success_table(frame[frame["fault"] == FAULT_FREE], ["controller"])
    by_fault = _ordered(success_table(frame, ["fault", "controller"]), "fault", list(FAULT_ORDER))
    paired = paired_table(faulted) if len(controllers) > 1 else None
    samples = frame["sample"].nunique()
    wall = table["wall_time_s"].sum() if "wall_time_s" in table.columns else math.nan
    parts = [f"Campaign `{identity.get('name')}`: {samples} samples × {len(controllers)} controllers = "
             f"{len(frame)} runs ({len(frame[frame['fault'] == FAULT_FREE]) // max(1, len(controllers))} fault-free "
             f"samples); success = the strict rule of `dsmc_pin/verdict.py`. Sum of the runs' wall times: "
             f"{wall:.0f} s.", "",
             "**All faults** (fault-free samples left out):", "",
             _md(["controller"] + _HEAD, _stats_rows(overall, ["controller"])), ""]
    if len(free):
        parts += ["**Fault-free** (each controller's baseline pass rate):", "",
                  _md(["controller"] + _HEAD, _stats_rows(free, ["controller"])), ""]
    parts += ["**Per fault type:**", "", _md(["fault", "controller"] + _HEAD, _stats_rows(by_fault,
                                                                                         ["fault", "controller"])), ""]
    if paired is not None:
        rows = [[r["first"], r["second"], str(r["n"]), str(r["wins"]), str(r["losses"]), str(r["ties"]),
                 f"{100 * r['difference']:+.1f} pts" if r["n"] else "–", f"{r['mcnemar_p']:.3g}"]
                for _, r in paired.iterrows()]
        parts += ["**Paired differences** (the same faulted samples; wins: only the first succeeded):", "",
                  _md(["first", "second", "paired samples", "wins", "losses", "ties", "difference", "McNemar p"],
                      rows), ""]
    png = figure(overall, by_fault, controllers, out / "headline.png")
    parts += [f"![success against torque TV, and per fault type]({png.name})", ""]
    return "\n".join(parts)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python scripts/headline.py CAMPAIGN_OUT_DIR", file=sys.stderr)
        return 2
    out = Path(argv[0])
    for name in ("campaign.json", "results.parquet"):
        if not (out / name).is_file():
            print(f"headline: {out / name} not found: give a finished campaign folder", file=sys.stderr)
            return 2
    text = headline(out)
    print(text)
    atomic_write_text(out / "headline.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
