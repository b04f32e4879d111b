"""Issue 20 §4, the ablations: which layer of the corrected DSMC buys what.

From a finished ``campaigns/ablation.toml`` folder (the headline's samples, each run by
``ctc-pid``, ``ctc-pid+obs``, ``ctc-pid+est``, ``dsmc`` and ``dsmc-noadapt``: one layer
at a time, dsmc_pin/controllers/ablations.py) and, optionally, a finished
``campaigns/ablation-diag.toml`` folder (its first samples, ``dsmc`` and ``ctc-pid+est``
with and without the diagnosis and accommodation), this prints, as README-ready
markdown (also written to ``ABLATION_DIR/ablation.md``):

* per controller over all faults (the fault-free samples left out) and on the
  fault-free samples: n, successes, the success rate with its 95 % Wilson interval,
  diverged, healthy joints abandoned, the worst final error's median, the torque TV's
  median (:func:`dsmc_pin.campaigns.summary.success_table`);
* success per fault type and controller, with intervals;
* per layer added (from → to, on the same faulted samples): wins (only the controller
  with the layer succeeded), losses (only the one without), ties, the difference and
  McNemar's exact p-value (:func:`dsmc_pin.campaigns.summary.paired_table`), and on
  which fault types the wins and losses fall;
* with the diagnosis folder: a check that the runs both campaigns share (the same
  sample, the same controller) have the same verdict.

Success is the strict rule of :mod:`dsmc_pin.verdict` (the table's ``success``).

    dsmc-pin campaign campaigns/ablation.toml --out results/ablation
    dsmc-pin campaign campaigns/ablation-diag.toml --out results/ablation-diag
    python scripts/ablation.py results/ablation results/ablation-diag
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dsmc_pin.atomic import atomic_write_text
from dsmc_pin.campaigns.summary import (
    FAULT_FREE,
    paired_table,
    success_table,
    verdict_frame,
)
from dsmc_pin.campaigns.summary import markdown_number as _g
from dsmc_pin.campaigns.summary import markdown_percent as _pct
from dsmc_pin.campaigns.summary import markdown_table as _md

#: The controllers of the ablation, in the order of the layers.
CONTROLLERS = ("ctc-pid", "ctc-pid+obs", "ctc-pid+est", "dsmc", "dsmc-noadapt")
DIAG_CONTROLLERS = ("dsmc", "dsmc+diag", "ctc-pid+est", "ctc-pid+est+diag")
#: (without, with, the layer added): each pair differs by one layer.
LAYERS = (
    ("ctc-pid", "ctc-pid+obs", "the kinematic observer"),
    ("ctc-pid+obs", "ctc-pid+est", "the k̂/b̂ estimator"),
    ("ctc-pid+est", "dsmc", "the sliding-mode term ρ2 sat(σ/δ)"),
    ("ctc-pid+obs", "dsmc-noadapt", "the sliding-mode term, without the estimator"),
    ("dsmc-noadapt", "dsmc", "the estimator, with the sliding-mode term"),
    ("ctc-pid", "dsmc", "all three (ctc-pid → dsmc)"),
)
DIAG_LAYERS = (
    ("dsmc", "dsmc+diag", "the diagnosis and accommodation, to dsmc"),
    ("ctc-pid+est", "ctc-pid+est+diag", "the diagnosis and accommodation, to ctc-pid+est"),
    ("ctc-pid+est+diag", "dsmc+diag", "the sliding-mode term, with the diagnosis"),
)
#: Fault labels in the order the tables list them (the headline's).
FAULT_ORDER = (FAULT_FREE, "free swing", "partial loss", "locked", "stuck", "bias", "intermittent", "drift")


def fault_label(row: dict) -> str:
    """The fault type, a loss split into the free swing (k = 0) and a partial loss."""
    kind = row.get("fault.type")
    if kind == "none":
        return FAULT_FREE
    if kind == "loss":
        factor = row.get("fault.factor")
        return "free swing" if factor is not None and float(factor) == 0.0 else "partial loss"
    return str(kind)


def load(out: Path):
    """(verdict frame with the fault labels above, campaign identity, table) of a campaign folder."""
    import pandas as pd

    identity = json.loads((out / "campaign.json").read_text(encoding="utf-8"))["identity"]
    table = pd.read_parquet(out / "results.parquet")
    rows = table.astype(object).where(table.notna(), None).to_dict("records")
    frame = verdict_frame(rows, list(identity.get("pair") or ["controller"]))
    frame["fault"] = [fault_label(r) for r in rows]
    return frame, identity, table


def _ordered(frame, names) -> list[str]:
    present = list(dict.fromkeys(frame["controller"]))
    return [c for c in names if c in present] + [c for c in present if c not in names]


def controller_table(frame, order: list[str]) -> str:
    """Per controller: all faults, then the fault-free samples."""
    faulted = frame[frame["fault"] != FAULT_FREE]
    free = frame[frame["fault"] == FAULT_FREE]
    t_all = success_table(faulted, ["controller"]).set_index("controller")
    t_free = success_table(free, ["controller"]).set_index("controller") if len(free) else None
    rows = []
    for c in order:
        r = t_all.loc[c]
        cells = [c, str(int(r["n"])), f"{int(r['successes'])} ({_pct(r['success_rate'])})",
                 f"{_pct(r['ci95_low'])} – {_pct(r['ci95_high'])}", str(int(r["diverged"])),
                 str(int(r["healthy_abandoned"])),
                 _g(r["worst_final_error_median"]), _g(r["torque_tv_median"])]
        if t_free is not None and c in t_free.index:
            f = t_free.loc[c]
            cells += [f"{int(f['successes'])}/{int(f['n'])}", _g(f["worst_final_error_median"]),
                      _g(f["torque_tv_median"])]
        rows.append(cells)
    head = ["controller", "faulted n", "success", "95 % CI (Wilson)", "diverged", "healthy joint abandoned",
            "worst final error median (rad)", "torque TV median (N·m/s)", "fault-free success",
            "fault-free final error median (rad)", "fault-free TV median"]
    return _md(head[:len(rows[0])], rows)


def fault_table(frame, order: list[str]) -> str:
    """Success per fault type (rows) and controller (columns): k/n and the Wilson interval."""
    t = success_table(frame, ["fault", "controller"]).set_index(["fault", "controller"])
    faults = [f for f in FAULT_ORDER if f in set(frame["fault"])]
    rows = []
    for f in faults:
        cells = [f, str(int(t.loc[(f, order[0]), "n"]))]
        for c in order:
            r = t.loc[(f, c)]
            cells.append(f"{int(r['successes'])} ({_pct(r['ci95_low'])}–{_pct(r['ci95_high'])})")
        rows.append(cells)
    return _md(["fault", "n"] + list(order), rows)


def _where(frame, without: str, with_: str) -> tuple[str, str]:
    """Per fault type, the samples only ``with_`` succeeded on, and only ``without``."""
    wide = frame.pivot_table(index="sample", columns="controller", values="success", aggfunc="first")
    fault = frame.drop_duplicates("sample").set_index("sample")["fault"]
    both = wide[[without, with_]].dropna().astype(bool)
    won = both.index[both[with_] & ~both[without]]
    lost = both.index[~both[with_] & both[without]]

    def text(index) -> str:
        counts = fault.loc[index].value_counts()
        return ", ".join(f"{f} {counts[f]}" for f in FAULT_ORDER if f in counts) or "–"

    return text(won), text(lost)


def layer_table(frame, layers) -> tuple[str, list[dict]]:
    """Per layer (without → with), on the faulted samples both ran: wins of the controller
    with the layer, losses, ties, the difference, McNemar's p, where they fall."""
    faulted = frame[frame["fault"] != FAULT_FREE]
    paired = paired_table(faulted)
    rows, numbers = [], []
    for without, with_, what in layers:
        hit = paired[(paired["first"] == with_) & (paired["second"] == without)]
        swap = hit.empty
        if swap:
            hit = paired[(paired["first"] == without) & (paired["second"] == with_)]
        if hit.empty:
            continue
        r = hit.iloc[0]
        wins, losses = (int(r["losses"]), int(r["wins"])) if swap else (int(r["wins"]), int(r["losses"]))
        diff = (wins - losses) / r["n"] if r["n"] else float("nan")
        won, lost = _where(faulted, without, with_)
        rows.append([f"+ {what}", f"{without} → {with_}", str(r["n"]), str(wins), str(losses), str(r["ties"]),
                     f"{100 * diff:+.1f} pts", f"{r['mcnemar_p']:.3g}", won, lost])
        numbers.append({"layer": what, "without": without, "with": with_, "n": int(r["n"]), "wins": wins,
                        "losses": losses, "ties": int(r["ties"]), "difference": diff,
                        "mcnemar_p": float(r["mcnemar_p"]), "wins_by_fault": won, "losses_by_fault": lost})
    head = ["layer added", "from → to", "paired faulted samples", "wins", "losses", "ties", "difference",
            "McNemar p", "wins by fault", "losses by fault"]
    return _md(head, rows), numbers


def consistency(frame, frame_diag) -> tuple[int, int]:
    """(runs the two campaigns share by sample and controller, how many have another verdict)."""
    a = frame.set_index(["sample", "controller"])["success"]
    b = frame_diag.set_index(["sample", "controller"])["success"]
    common = a.index.intersection(b.index)
    return len(common), int((a.loc[common] != b.loc[common]).sum())


def report(out: Path, diag: Path | None = None) -> tuple[str, dict]:
    frame, identity, table = load(out)
    order = _ordered(frame, CONTROLLERS)
    samples = frame["sample"].nunique()
    n_free = frame[frame["fault"] == FAULT_FREE]["sample"].nunique()
    parts = [f"Campaign `{identity.get('name')}`: {samples} samples ({n_free} fault-free) × {len(order)} "
             f"controllers = {len(frame)} runs; success = the strict rule of `dsmc_pin/verdict.py`; sum of the "
             f"runs' wall times {table['wall_time_s'].sum():.0f} s.", "",
             "**Per controller** (all faults: the fault-free samples left out; then the fault-free samples):", "",
             controller_table(frame, order), "",
             "**Success per fault type** (successes and 95 % Wilson interval):", "",
             fault_table(frame, order), ""]
    layers_md, numbers = layer_table(frame, LAYERS)
    parts += ["**What each layer buys** (the same faulted samples; wins: only the controller with the layer "
              "succeeded, losses: only the one without it):", "", layers_md, ""]
    out_numbers: dict = {"samples": samples, "layers": numbers}
    if diag is not None:
        frame_d, identity_d, table_d = load(diag)
        order_d = _ordered(frame_d, DIAG_CONTROLLERS)
        shared, differ = consistency(frame, frame_d)
        samples_d = frame_d["sample"].nunique()
        parts += [f"**The diagnosis layer**, campaign `{identity_d.get('name')}`: its first {samples_d} samples "
                  f"({frame_d[frame_d['fault'] == FAULT_FREE]['sample'].nunique()} fault-free) × {len(order_d)} = "
                  f"{len(frame_d)} runs; sum of the runs' wall times {table_d['wall_time_s'].sum():.0f} s. The "
                  f"{shared} runs it shares with `{identity.get('name')}` (the same sample and controller): "
                  f"{differ} with another verdict.", "",
                  controller_table(frame_d, order_d), "", fault_table(frame_d, order_d), ""]
        diag_md, diag_numbers = layer_table(frame_d, DIAG_LAYERS)
        parts += [diag_md, ""]
        out_numbers.update(diag_samples=samples_d, diag_layers=diag_numbers, shared_runs=shared,
                           shared_runs_other_verdict=differ)
    return "\n".join(parts), out_numbers


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (1, 2):
        print("usage: python scripts/ablation.py ABLATION_DIR [ABLATION_DIAG_DIR]", file=sys.stderr)
        return 2
    dirs = [Path(a) for a in argv]
    for d in dirs:
        for name in ("campaign.json", "results.parquet"):
            if not (d / name).is_file():
                print(f"ablation: {d / name} not found: give a finished campaign folder", file=sys.stderr)
                return 2
    text, numbers = report(dirs[0], dirs[1] if len(dirs) > 1 else None)
    print(text)
    atomic_write_text(dirs[0] / "ablation.md", text + "\n")
    atomic_write_text(dirs[0] / "ablation.json", json.dumps(numbers, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
