"""The targets table of issue 19 from a finished ``campaigns/generalisation.toml`` folder.

Every sample of that campaign is run by three controllers with the same seed: ``dsmc+diag``
(the adaptive DSMC with the diagnosis and accommodation), ``dsmc`` (without them) and
``ctc-pid``.  From the campaign's table (``results.csv``: the strict verdict of
:mod:`dsmc_pin.verdict` per run) and its metrics (``results.jsonl``) this prints, as
README-ready markdown (also written to ``DIR/generalisation.md``):

* healthy joints abandoned by ``dsmc+diag`` (the verdict's ``healthy_abandoned``);
* fault-free samples (no varied fault, no second fault) where the diagnosis raised any
  alarm (metrics ``diagnosis_events`` not empty);
* do no harm, per pair: the worst final-second error over the judged joints (the
  verdict's ``worst_final_error``, the same judged joints for every controller) of A
  within ``max(1.5 × B's, 0.01 rad)``, and A never diverged where B did not; for A =
  ``dsmc+diag`` against B = ``ctc-pid`` and against B = ``dsmc``, and ``dsmc`` against
  ``ctc-pid``; per arm too;
* healthy arm (fault-free samples): ``dsmc``'s steady error (metrics
  ``steady_max_error``, max over joints) within 2× ``ctc-pid``'s; its k̂ over the steady
  window (``k_hat_steady_min/max``) within 10 % of 1, and never at a bound;
* sensor faults: share classified as a sensor fault by the diagnosis (a class of
  :data:`dsmc_pin.diagnosis.CODES` whose name starts with ``encoder`` or ``velocity`` or
  is ``sensor_suspect``), and share with an actuator accommodation (``lost_joints``).

    dsmc-pin campaign campaigns/generalisation.toml --out results/generalisation
    python scripts/generalisation.py results/generalisation
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from dsmc_pin.atomic import atomic_write_text
from dsmc_pin.campaigns.store import read_results, read_table
from dsmc_pin.verdict import left_passive

A_DIAG, A_PLAIN, BASE = "dsmc+diag", "dsmc", "ctc-pid"
SENSOR_FAULTS = ("encoder_bias", "frozen_encoder", "encoder_noise", "velocity_sensor")
#: The DSMC's default projection bounds of k̂ (DSMCParams.k_min, k_max).
K_BOUNDS = (0.05, 1.5)


def _num(x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return math.nan
    return v


def _true(x) -> bool:
    return str(x).strip().lower() in ("true", "1", "1.0")


def _unexcused(run: dict) -> set:
    """Joints classified lost at the end that the run's faults do not excuse."""
    excl = {j.strip() for j in str(run.get("excluded_joints") or "").split(",") if j.strip() and j.strip() != "nan"}
    return set(run["metrics"].get("lost_joints") or []) - excl


def _count(x) -> int:
    """A table cell holding a count (missing, empty or NaN: 0)."""
    v = _num(x)
    return 0 if math.isnan(v) else int(v)


def load(out: Path) -> dict:
    """{sample: {controller label: run}} with each run's table row and metrics."""
    rows = read_table(out / "results.csv")
    metrics = {k: r.get("metrics") or {} for k, r in read_results(out).items()}
    samples: dict = {}
    for r in rows:
        run = dict(r)
        run["metrics"] = metrics.get(r["key"], {})
        samples.setdefault(int(r["sample"]), {})[r["controller"]] = run
    return samples


def _no_harm(a: dict, b: dict) -> bool:
    """A's worst final error within max(1.5 × B's, 0.01) and A not diverged unless B is."""
    if a["outcome"] == "diverged":
        return b["outcome"] == "diverged"
    if b["outcome"] == "diverged":
        return True
    ea, eb = _num(a.get("worst_final_error")), _num(b.get("worst_final_error"))
    if math.isnan(ea):
        return math.isnan(eb)
    return ea <= max(1.5 * (0.0 if math.isnan(eb) else eb), 0.01)


def _share(ok: int, n: int) -> str:
    return "–" if n == 0 else f"{ok}/{n} = {100.0 * ok / n:.1f} %"


def _fault_free(run: dict) -> bool:
    return run.get("fault.type") == "none" and run.get("second") == "single"


def classified_sensor(m: dict) -> bool:
    for ev in m.get("diagnosis_events") or []:
        cls = str(ev.get("class", ev.get("classified_as", "")))
        if cls.startswith(("encoder", "velocity")) or cls == "sensor_suspect":
            return True
    return False


def _median(xs: list) -> float:
    xs = sorted(x for x in xs if not math.isnan(x))
    if not xs:
        return math.nan
    m = len(xs) // 2
    return xs[m] if len(xs) % 2 else 0.5 * (xs[m - 1] + xs[m])


def _friction_label(x) -> str:
    try:
        d = json.loads(x) if isinstance(x, str) else dict(x or {})
    except (TypeError, ValueError):
        return str(x)
    return f"{float(d.get('viscous', 0.0)):g} / {float(d.get('coulomb', 0.0)):g}"


def _healthy(c: dict) -> tuple[bool, float, bool]:
    """A fault-free sample's (dsmc's steady error within 2x ctc-pid's, its k̂'s largest
    deviation from 1 over the steady window (nan: not recorded), its k̂ at a bound)."""
    mp, mb = c[A_PLAIN]["metrics"], c[BASE]["metrics"]
    sp, sb = mp.get("steady_max_error"), mb.get("steady_max_error")
    s_ok = bool(sp and sb and max(sp) <= 2.0 * max(sb))
    lo, hi = mp.get("k_hat_steady_min"), mp.get("k_hat_steady_max")
    if not (lo and hi):
        return s_ok, math.nan, False
    dev = max(max(abs(x - 1.0) for x in lo), max(abs(x - 1.0) for x in hi))
    return s_ok, dev, min(lo) <= K_BOUNDS[0] or max(hi) >= K_BOUNDS[1]


def table(samples: dict) -> tuple[str, dict]:
    """The targets table (markdown) and its numbers.  Samples run by dsmc and ctc-pid are
    counted; the rows about the diagnosis count those run by dsmc+diag too (a campaign
    without that variant, campaigns/generalisation.toml as committed, leaves them at 0/0)."""
    full = {s: c for s, c in samples.items() if {A_PLAIN, BASE} <= set(c)}
    diag = {s: c for s, c in full.items() if A_DIAG in c}
    n, nd = len(full), len(diag)
    out: dict = {"samples": n, "samples_with_diagnosis": nd}
    # the verdict's healthy_abandoned is a count of joints: the runs with one or more, and
    # the joints (counting it as a boolean read a run with two abandoned joints as none)
    lost = [_count(c[A_DIAG].get("healthy_abandoned")) for c in diag.values()]
    abandoned, abandoned_joints = sum(x > 0 for x in lost), sum(lost)
    # the diagnosis's own classes at the end (lost_joints), acted on or not: the joints
    # classified free swing, stuck or locked that the scenario's faults do not excuse
    classified = sum(bool(_unexcused(c[A_DIAG])) for c in diag.values())
    free = [c for c in full.values() if _fault_free(c[BASE])]
    free_d = [c for c in diag.values() if _fault_free(c[BASE])]
    alarms = sum(bool(c[A_DIAG]["metrics"].get("diagnosis_events")) for c in free_d)
    pairs = {(A_DIAG, BASE): 0, (A_DIAG, A_PLAIN): 0, (A_PLAIN, BASE): 0}
    div = {k: 0 for k in pairs}
    per_arm: dict = {}
    for c in full.values():
        arm = c[BASE].get("arm", "?")
        pa = per_arm.setdefault(arm, {"n": 0, **{k: 0 for k in pairs}})
        pa["n"] += 1
        pa["nd"] = pa.get("nd", 0) + (A_DIAG in c)
        for a, b in pairs:
            if a not in c:
                continue
            ok = _no_harm(c[a], c[b])
            pairs[(a, b)] += ok
            pa[(a, b)] += ok
            div[(a, b)] += c[a]["outcome"] == "diverged" and c[b]["outcome"] != "diverged"
    per_fault: dict = {}
    for c in full.values():
        a, b = c[A_PLAIN], c[BASE]
        ok, nn, dv = per_fault.get(a.get("fault.type", "?"), (0, 0, 0))
        per_fault[a.get("fault.type", "?")] = (ok + _no_harm(a, b), nn + 1,
                                               dv + (a["outcome"] == "diverged" and b["outcome"] != "diverged"))
    per_friction: dict = {}
    steady_ok = k_ok = k_bound = 0
    k_dev = 0.0
    for c in free:
        s_ok, dev, bound = _healthy(c)
        fr = _friction_label(c[BASE].get("arm.friction"))
        nn, so, ko, kb = per_friction.get(fr, (0, 0, 0, 0))
        per_friction[fr] = (nn + 1, so + s_ok, ko + (dev <= 0.1), kb + bound)
        steady_ok += s_ok
        k_ok += dev <= 0.1
        k_bound += bound
        if not math.isnan(dev):
            k_dev = max(k_dev, dev)
    sensor = [c for c in diag.values() if c[A_DIAG].get("fault.type") in SENSOR_FAULTS]
    sensor_cls = sum(classified_sensor(c[A_DIAG]["metrics"]) for c in sensor)
    sensor_acc = sum(bool(left_passive(c[A_DIAG]["metrics"])) for c in sensor)
    by_type = {t: [classified_sensor(c[A_DIAG]["metrics"]) for c in sensor if c[A_DIAG].get("fault.type") == t]
               for t in SENSOR_FAULTS}
    per_type = ", ".join(f"{t} {sum(v)}/{len(v)}" for t, v in by_type.items() if v)
    out.update(abandoned=abandoned, abandoned_joints=abandoned_joints, classified_lost=classified,
               fault_free=len(free), fault_free_with_diagnosis=len(free_d), alarms=alarms,
               no_harm={f"{a} vs {b}": pairs[(a, b)] for a, b in pairs},
               diverged_where_base_did_not={f"{a} vs {b}": div[(a, b)] for a, b in pairs},
               steady_ok=steady_ok, k_ok=k_ok, k_at_bound=k_bound, k_max_deviation=k_dev,
               sensor=len(sensor), sensor_classified=sensor_cls, sensor_accommodated=sensor_acc)
    rows = [
        ("healthy joints abandoned by dsmc+diag (runs; joints)", "0",
         f"{abandoned} runs; {abandoned_joints} joints" if nd else "–"),
        ("runs ending with a healthy joint classified lost, acted on or not (dsmc+diag)", "(0)",
         str(classified) if nd else "–"),
        ("fault-free runs with any alarm (dsmc+diag)", "≤ 1 %", _share(alarms, len(free_d))),
        ("do no harm: dsmc+diag vs ctc-pid (final-second worst error ≤ max(1.5×, 0.01 rad))", "≥ 99 %",
         _share(pairs[(A_DIAG, BASE)], nd) + f"; diverged where ctc-pid did not: {div[(A_DIAG, BASE)]}"),
        ("diagnosis does no harm: dsmc+diag vs dsmc, same rule", "≥ 99 %",
         _share(pairs[(A_DIAG, A_PLAIN)], nd) + f"; diverged where dsmc did not: {div[(A_DIAG, A_PLAIN)]}"),
        ("the estimator does no harm: dsmc vs ctc-pid, same rule", "(≥ 99 %)", _share(pairs[(A_PLAIN, BASE)], n)
         + f"; diverged where ctc-pid did not: {div[(A_PLAIN, BASE)]}"),
        ("healthy arm: dsmc's steady error ≤ 2× ctc-pid's", "all", _share(steady_ok, len(free))),
        ("healthy arm: dsmc's k̂ within 10 % of 1 after 2 s", "all",
         _share(k_ok, len(free)) + f"; largest deviation {k_dev:.3g}"),
        ("healthy arm: dsmc's k̂ at a bound (0.05 or 1.5)", "never", str(k_bound)),
        ("sensor faults classified as sensor faults (dsmc+diag)", "≥ 90 %",
         _share(sensor_cls, len(sensor)) + (f" ({per_type})" if per_type else "")),
        ("sensor faults with an actuator accommodation (dsmc+diag)", "never", str(sensor_acc) if nd else "–"),
    ]
    md = ["| what | target | measured |", "|---|---|---|"] + [f"| {a} | {b} | {c} |" for a, b, c in rows]
    md += ["", "Do no harm of dsmc against ctc-pid per fault type (the varied fault; 'double' samples add a "
           "50 % loss on the first joint):", "", "| fault | samples | no harm | diverged where ctc-pid did not |",
           "|---|---|---|---|"]
    for ft, (ok, nn, dv) in sorted(per_fault.items()):
        md.append(f"| {ft} | {nn} | {_share(ok, nn)} | {dv} |")
    md += ["", "Healthy arm (fault-free samples) by the plant's friction level (viscous / Coulomb before "
           "`friction_scale`):", "", "| friction | samples | dsmc's steady error ≤ 2× ctc-pid's | k̂ within 10 % of 1 "
           "| k̂ at a bound |", "|---|---|---|---|---|"]
    for fr, (nn, so, ko, kb) in sorted(per_friction.items()):
        md.append(f"| {fr} | {nn} | {_share(so, nn)} | {_share(ko, nn)} | {kb} |")
    md += ["", "Strict success (dsmc_pin/verdict.py) and the median final-second worst error, faulted and "
           "fault-free samples:", "",
           "| controller | faulted success | fault-free success | faulted median error (rad) "
           "| fault-free median error (rad) |", "|---|---|---|---|---|"]
    for ctrl in (A_DIAG, A_PLAIN, BASE):
        rows_c = [(c[ctrl], _fault_free(c[BASE])) for c in full.values() if ctrl in c]
        if not rows_c:
            continue
        fa = [r for r, ff in rows_c if not ff]
        fr_ = [r for r, ff in rows_c if ff]
        med = lambda rs: _median([_num(r.get("worst_final_error")) for r in rs])  # noqa: E731
        md.append(f"| {ctrl} | {_share(sum(_true(r.get('success')) for r in fa), len(fa))} | "
                  f"{_share(sum(_true(r.get('success')) for r in fr_), len(fr_))} | {med(fa):.3g} | {med(fr_):.3g} |")
    md += ["", "Do no harm per arm (share of the arm's samples):", "",
           "| arm | samples | dsmc+diag vs ctc-pid | dsmc+diag vs dsmc | dsmc vs ctc-pid |", "|---|---|---|---|---|"]
    for arm, pa in sorted(per_arm.items()):
        md.append(f"| {arm} | {pa['n']} | " + " | ".join(_share(pa[k], pa["nd"] if k[0] == A_DIAG else pa["n"])
                                                        for k in pairs) + " |")
    return "\n".join(md), out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python scripts/generalisation.py CAMPAIGN_OUT_DIR", file=sys.stderr)
        return 2
    out = Path(argv[0])
    for name in ("campaign.json", "results.csv", "results.jsonl"):
        if not (out / name).is_file():
            print(f"generalisation: {out / name} not found: give a finished campaign folder", file=sys.stderr)
            return 2
    text, numbers = table(load(out))
    head = (f"Campaign `{out.name}`: {numbers['samples']} paired samples run by dsmc and ctc-pid "
            f"({numbers['fault_free']} fault-free), {numbers['samples_with_diagnosis']} of them by dsmc+diag too "
            f"({numbers['fault_free_with_diagnosis']} fault-free); the strict verdict of dsmc_pin/verdict.py.\n\n")
    print(head + text)
    atomic_write_text(out / "generalisation.md", head + text + "\n")
    atomic_write_text(out / "generalisation.json", json.dumps(numbers, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
