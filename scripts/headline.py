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

``--samples A:B`` keeps the samples A to B - 1 only (sample indices, the pair ids):
the held-out samples of a tuning (``dsmc-pin tune ... --holdout-seeds A:B``).
``--default DIR2`` adds the tuned-vs-default comparison: DIR is then the run with the
tuned gains (``campaigns/headline-tuned.toml``) and DIR2 the run with the default gains
(``campaigns/headline.toml``), on the same samples (checked: the same seed and draws per
sample); per controller, on the (selected) faulted samples: success with the default
and with the tuned gains and their Wilson intervals, the paired wins and losses of the
tuned gains against the default ones with McNemar's p, the fault-free pass rates, the
median torque TVs; and the gains, read from the preset files the tuned run names
(their SHA-256 checked against the run's identity).

    dsmc-pin campaign campaigns/headline.toml --out results/headline
    python scripts/headline.py results/headline
    dsmc-pin campaign campaigns/headline-tuned.toml --out results/headline-tuned
    python scripts/headline.py results/headline-tuned --samples 150:650 --default results/headline
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import sys
from pathlib import Path

from dsmc_pin.atomic import atomic_write, atomic_write_text
from dsmc_pin.campaigns.summary import (
    FAULT_FREE,
    mcnemar_exact,
    paired_table,
    success_table,
    verdict_frame,
    wilson_interval,
)
from dsmc_pin.campaigns.summary import markdown_number as _g
from dsmc_pin.campaigns.summary import markdown_percent as _pct
from dsmc_pin.campaigns.summary import markdown_table as _md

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


def _stats_rows(table, keys: list[str]) -> list[list[str]]:
    return [[str(r[k]) for k in keys] + [
        str(r["n"]), f"{r['successes']} ({_pct(r['success_rate'])})",
        f"{_pct(r['ci95_low'])} – {_pct(r['ci95_high'])}", str(r["diverged"]), str(r["healthy_abandoned"]),
        f"{_g(r['worst_final_error_median'])} / {_g(r['worst_final_error_p95'])}", _g(r["torque_tv_median"])]
        for _, r in table.iterrows()]


_HEAD = ["n", "success", "95 % CI (Wilson)", "diverged", "healthy joint abandoned",
         "worst final error median / p95 (rad)", "torque TV median (N·m/s)"]


def parse_samples(text: str) -> range:
    """``"A:B"`` as the sample indices A, ..., B - 1 (A < B)."""
    m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", text or "")
    if not m or int(m[1]) >= int(m[2]):
        raise ValueError(f"--samples expects START:STOP, sample indices with START < STOP (e.g. 150:600), "
                         f"got {text!r}")
    return range(int(m[1]), int(m[2]))


def load_frame(out: Path, samples: range | None = None):
    """The campaign folder's table as a :func:`~dsmc_pin.campaigns.summary.verdict_frame`,
    with the headline's fault labels, and the campaign identity (``campaign.json``);
    only the samples in ``samples`` when given (the table too)."""
    import pandas as pd

    identity = json.loads((out / "campaign.json").read_text(encoding="utf-8"))["identity"]
    table = pd.read_parquet(out / "results.parquet")
    if samples is not None:
        table = table[table["sample"].isin(list(samples))].reset_index(drop=True)
        if table.empty:
            raise ValueError(f"{out}: no run of samples {samples.start}:{samples.stop}")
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
    from matplotlib.ticker import NullFormatter
    ax.xaxis.set_minor_formatter(NullFormatter())     # the minor decades' labels overlapped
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


def headline(out: Path, samples: range | None = None) -> str:
    """The markdown text of the headline of the campaign folder ``out`` (and its figure),
    on ``samples`` only when given."""
    frame, identity, table = load_frame(out, samples)
    controllers = list(dict.fromkeys(frame["controller"]))
    faulted = frame[frame["fault"] != FAULT_FREE]
    overall = success_table(faulted, ["controller"])
    free = success_table(frame[frame["fault"] == FAULT_FREE], ["controller"])
    by_fault = _ordered(success_table(frame, ["fault", "controller"]), "fault", list(FAULT_ORDER))
    paired = paired_table(faulted) if len(controllers) > 1 else None
    n_samples = frame["sample"].nunique()
    wall = table["wall_time_s"].sum() if "wall_time_s" in table.columns else math.nan
    chosen = "" if samples is None else f" (samples {samples.start}:{samples.stop} only)"
    parts = [f"Campaign `{identity.get('name')}`{chosen}: {n_samples} samples × {len(controllers)} controllers = "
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


# ---------------------------------------------------------------------------- tuned vs default
#: Where a tuned run's preset references are looked for (the campaign files live in campaigns/).
ROOT = Path(__file__).resolve().parent.parent


def draws(table, identity: dict):
    """Per sample (the index, sorted): what was drawn for it, as text: its seed, the
    fault's fields and the [vary] keys that are not paired."""
    pair = set(identity.get("pair") or [])
    vary = [k for k in (identity.get("vary") or {}) if k not in pair and k in table.columns]
    cols = ["seed"] + [c for c in table.columns if c.startswith("fault.")] + vary
    per = table[["sample"] + cols].drop_duplicates("sample").set_index("sample").sort_index()
    return per.map(repr)


def comparison(tuned, default):
    """Per controller of the tuned run (``tuned`` and ``default`` are :func:`load_frame`
    results on the same samples): on the faulted samples, n, successes and Wilson
    interval with the default and with the tuned gains, the paired wins (only tuned
    succeeded) and losses (only default) with McNemar's exact p, the median torque
    TVs; on the fault-free samples, each one's pass count.  A ValueError when the two
    runs do not hold the same samples (seed and draws) or a controller is missing."""
    import pandas as pd

    (tf, ti, tt), (df, di, dt) = tuned, default
    a, b = draws(tt, ti), draws(dt, di)
    if list(a.index) != list(b.index) or list(a.columns) != list(b.columns) or not a.equals(b):
        raise ValueError("the tuned and the default runs do not hold the same samples (their seeds or draws "
                         "differ): compare runs of campaigns with the same seed and axes")
    missing = sorted(set(tf["controller"]) - set(df["controller"]))
    if missing:
        raise ValueError(f"the default run has no controller {', '.join(missing)}")
    rows = []
    for c in dict.fromkeys(tf["controller"]):
        row: dict = {"controller": c}
        success = {}
        for tag, fr in (("default", df), ("tuned", tf)):
            mine = fr[fr["controller"] == c]
            faulted, free = mine[mine["fault"] != FAULT_FREE], mine[mine["fault"] == FAULT_FREE]
            k, n = int(faulted["success"].sum()), len(faulted)
            lo, hi = wilson_interval(k, n)
            tv = faulted["torque_tv"].dropna()
            row.update({f"{tag}_n": n, f"{tag}_successes": k, f"{tag}_rate": k / n if n else math.nan,
                        f"{tag}_ci95_low": lo, f"{tag}_ci95_high": hi, f"{tag}_free_n": len(free),
                        f"{tag}_free_successes": int(free["success"].sum()),
                        f"{tag}_tv_median": float(tv.median()) if len(tv) else math.nan})
            success[tag] = faulted.set_index("sample")["success"].astype(bool)
        both = pd.concat([success["tuned"].rename("t"), success["default"].rename("d")], axis=1).dropna()
        t, d = both["t"].astype(bool), both["d"].astype(bool)
        wins, losses = int((t & ~d).sum()), int((~t & d).sum())
        row.update({"paired_n": len(both), "wins": wins, "losses": losses, "mcnemar_p": mcnemar_exact(wins, losses)})
        rows.append(row)
    return pd.DataFrame(rows)


def preset_gains(identity: dict, search: tuple[Path, ...] | None = None) -> dict[str, dict]:
    """Per variant of the paired axis that names a preset: {"controller", "ref", "gains",
    "tuning"} read from the preset file, found (relative to one of ``search`` or
    absolute; default: campaigns/ and the working folder) by the SHA-256 the run's
    identity recorded; "gains" None when no file with that digest is found."""
    from dsmc_pin.config import read_preset

    search = (ROOT / "campaigns", Path.cwd()) if search is None else search

    digests = identity.get("presets") or {}
    out = {}
    for key in identity.get("pair") or []:
        variants = ((identity.get("vary") or {}).get(key) or {}).get("variants") or {}
        for label, changes in variants.items():
            ctrl = changes.get("controller") if isinstance(changes, dict) else None
            ref = ctrl.get("preset") if isinstance(ctrl, dict) else None
            if not isinstance(ref, str):
                continue
            entry = {"controller": ctrl.get("name"), "ref": ref, "gains": None, "tuning": {}}
            for base in ([Path()] if Path(ref).is_absolute() else list(search)):
                path = base / ref
                if path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == digests.get(ref):
                    preset = read_preset(path)
                    entry.update(controller=preset.controller, gains=dict(preset.gains),
                                 tuning=dict(getattr(preset, "tuning", None) or {}))
                    break
            out[label] = entry
    return out


def _ci(lo: float, hi: float) -> str:
    return f"{_pct(lo)} – {_pct(hi)}"


def comparison_text(table, gains: dict[str, dict], samples: range | None) -> str:
    """The tuned-vs-default tables in markdown (:func:`comparison`, :func:`preset_gains`)."""

    where = "all samples" if samples is None else f"samples {samples.start}:{samples.stop}"
    rows = []
    for _, r in table.iterrows():
        rows.append([r["controller"],
                     f"{r['default_successes']}/{r['default_n']} ({_pct(r['default_rate'])})",
                     _ci(r["default_ci95_low"], r["default_ci95_high"]),
                     f"{r['tuned_successes']}/{r['tuned_n']} ({_pct(r['tuned_rate'])})",
                     _ci(r["tuned_ci95_low"], r["tuned_ci95_high"]),
                     f"{r['wins']} / {r['losses']}", f"{r['mcnemar_p']:.3g}",
                     f"{r['default_free_successes']}/{r['default_free_n']}",
                     f"{r['tuned_free_successes']}/{r['tuned_free_n']}",
                     f"{_g(r['default_tv_median'])} / {_g(r['tuned_tv_median'])}"])
    parts = [f"**Tuned vs default gains** ({where}; faulted samples unless marked fault-free; tuned-only / "
             "default-only: the paired samples only one of the two passed):", "",
             _md(["controller", "success, default gains", "95 % CI", "success, tuned gains", "95 % CI",
                  "tuned-only / default-only",
                  "McNemar p", "fault-free, default", "fault-free, tuned", "torque TV median default / tuned (N·m/s)"],
                 rows), ""]
    return "\n".join(parts + gains_text(list(table["controller"]), gains))


def _gain_cell(gains: dict, defaults: dict, searched: dict) -> str:
    """``k = v (default; in lo–hi)``, one per gain."""
    out = []
    for k, v in gains.items():
        notes = ([f"{defaults[k]:.4g}"] if defaults.get(k) is not None else []) + \
            ([f"in {searched[k][0]:.3g}–{searched[k][1]:.3g}"] if k in searched else [])
        out.append(f"{k} = {v:.4g}" + (f" ({'; '.join(notes)})" if notes else ""))
    return ", ".join(out)


def gains_text(controllers: list[str], gains: dict[str, dict]) -> list[str]:
    """The markdown lines of the tuned gains' table (:func:`preset_gains`), ``controllers`` first."""
    from dsmc_pin.campaigns.tune import search_space

    rows = []
    for label in list(dict.fromkeys([c for c in controllers if c in gains] + list(gains))):
        e = gains[label]
        if e["gains"] is None:
            rows.append([label, f"`{e['ref']}` not found with the digest the run recorded", "–", "–"])
            continue
        try:
            defaults = {g.name: g.default for g in search_space(e["controller"])}
        except Exception:  # noqa: BLE001 - an unregistered controller: its gains without defaults
            defaults = {}
        t = e["tuning"]
        trained = f"{t.get('train_successes')}/{t.get('train_n')} on samples {t.get('train_samples')}" if t else "–"
        study = (f"{t.get('sampler')}, {t.get('trials')} trials, seed {t.get('seed')}, best trial "
                 f"{t.get('best_trial')}" if t else "–")
        rows.append([label, _gain_cell(e["gains"], defaults, t.get("searched") or {}), trained, study])
    if not rows:
        return []
    return ["**The tuned gains** (the presets the tuned run names; in brackets the default and the searched range; "
            "training successes: all the training samples, fault-free ones included):", "",
            _md(["controller", "tuned gains (default; searched range)", "training successes", "study"], rows), ""]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python scripts/headline.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("out", metavar="CAMPAIGN_OUT_DIR", help="a finished campaign folder")
    parser.add_argument("--samples", metavar="A:B", help="only the samples A to B - 1 (e.g. the held-out 150:650)")
    parser.add_argument("--default", metavar="DIR", help="the default-gains run to compare CAMPAIGN_OUT_DIR (the "
                                                         "tuned run) with, on the same samples")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    dirs = [Path(args.out)] + ([Path(args.default)] if args.default else [])
    for d in dirs:
        for name in ("campaign.json", "results.parquet"):
            if not (d / name).is_file():
                print(f"headline: {d / name} not found: give a finished campaign folder", file=sys.stderr)
                return 2
    try:
        samples = parse_samples(args.samples) if args.samples is not None else None
        text = headline(dirs[0], samples)
        if args.default:
            tuned = load_frame(dirs[0], samples)
            table = comparison(tuned, load_frame(dirs[1], samples))
            text += "\n" + comparison_text(table, preset_gains(tuned[1]), samples)
    except ValueError as exc:
        print(f"headline: {exc}", file=sys.stderr)
        return 2
    print(text)
    name = "headline.md" if samples is None else f"headline-{samples.start}-{samples.stop}.md"
    atomic_write_text(dirs[0] / name, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
