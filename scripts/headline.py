"""The Monte-Carlo headline table from a finished ``campaigns/headline.toml`` run.

Per controller and fault type: scenarios, success rate (recovered, or degraded and
bounded after an accommodation; never "did not diverge"), median and 95th percentile of
the peak error, of the recovery time relative to the pre-fault band (a scenario that
never recovered counts as +inf) and of the detection delay (dsmc only: the diagnosis
runs on its residual), and the divergence rate.

    dsmc-pin campaign campaigns/headline.toml --out results/headline
    python scripts/headline.py results/headline
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from dsmc_pin.atomic import atomic_write_text
from dsmc_pin.campaigns.store import succeeded


def _label(params: dict) -> str:
    kind = params.get("fault.type")
    if kind == "loss" and params.get("fault.factor") == 0.0:
        return "free swing (loss, k = 0)"
    if kind == "loss":
        return "partial loss"
    return {"locked": "locked joint", "stuck": "stuck actuator"}.get(kind, kind)


def _q(values, p):
    v = np.asarray(values, dtype=float)
    if not v.size:
        return "–"
    with np.errstate(invalid="ignore"):
        x = float(np.percentile(v, p))
    return "never" if not np.isfinite(x) else f"{x:.3g}"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python scripts/headline.py CAMPAIGN_OUT_DIR", file=sys.stderr)
        return 2
    out = Path(argv[0])
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines() if line.strip()]
    groups: dict = defaultdict(list)
    for r in rows:
        groups[(r["params"]["controller"]["name"], _label(r["params"]))].append(r)
    lines = ["| controller | fault | scenarios | success | peak \\|e\\| median / p95 (rad) | back within 2× pre-fault "
             "band, median / p95 (s) | detection delay median / p95 (s) | diverged |",
             "|---|---|---|---|---|---|---|---|"]
    order = ["dsmc", "ctc-pid", "tde", "adrc", "smc-sat", "ctc-pd"]
    totals = defaultdict(lambda: [0, 0, 0])
    for ctrl in order:
        for fault in sorted({f for c, f in groups if c == ctrl}):
            g = groups[(ctrl, fault)]
            ok = [succeeded(r) for r in g]
            div = [r["outcome"] == "diverged" or bool((r.get("metrics") or {}).get("diverged")) for r in g]
            peaks, recs, dets = [], [], []
            for r in g:
                for f in (r.get("metrics") or {}).get("faults") or []:
                    if f.get("peak_error") is not None:
                        peaks.append(f["peak_error"])
                    rel = f.get("recovery_time_relative")
                    recs.append(np.inf if rel is None else rel)
                    if f.get("detection_delay") is not None:
                        dets.append(f["detection_delay"])
            lines.append(f"| {ctrl} | {fault} | {len(g)} | {100 * np.mean(ok):.0f} % | "
                         f"{_q(peaks, 50)} / {_q(peaks, 95)} | "
                         f"{_q(recs, 50)} / {_q(recs, 95)} | "
                         f"{(_q(dets, 50) + ' / ' + _q(dets, 95)) if dets else '–'} | {100 * np.mean(div):.0f} % |")
            t = totals[ctrl]
            t[0] += len(g)
            t[1] += sum(ok)
            t[2] += sum(div)
    lines.append("")
    lines.append("All faults: " + "; ".join(f"{c} {100 * t[1] / t[0]:.0f} % success, {100 * t[2] / t[0]:.0f} % "
                                           f"diverged ({t[0]} scenarios)" for c, t in totals.items() if t[0]))
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(out / "headline.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
