"""scripts/generalisation.py's targets table (issue 19 §3) on hand-made runs (no simulation):
the do-no-harm rule max(1.5x, 0.01 rad), a divergence counted only where the baseline
did not diverge, the healthy-arm rows and the per-fault and per-friction breakdowns."""

from __future__ import annotations

from helpers import load_script

gen = load_script("generalisation")
FRICTION = '{"coulomb":0.0,"viscous":0.0}'


def _run(err, *, fault="loss", outcome="ok", success=False, k=(1.0, 1.0), steady=(0.001,), second="single"):
    return {"outcome": outcome, "worst_final_error": "" if outcome == "diverged" else str(err),
            "fault.type": fault, "second": second, "arm": "paper", "arm.friction": FRICTION,
            "success": str(success), "metrics": {"steady_max_error": list(steady), "k_hat_steady_min": [k[0]],
                                                 "k_hat_steady_max": [k[1]]}}


def _samples():
    return {
        # within 1.5x: no harm
        0: {"dsmc": _run(0.03), "ctc-pid": _run(0.021)},
        # 0.04 > 1.5 x 0.021 and > 0.01: harm
        1: {"dsmc": _run(0.04), "ctc-pid": _run(0.021)},
        # below the 0.01 floor: no harm however large the ratio
        2: {"dsmc": _run(0.009), "ctc-pid": _run(0.001)},
        # dsmc diverged, ctc-pid did not: harm and a divergence
        3: {"dsmc": _run(0, outcome="diverged"), "ctc-pid": _run(5.0)},
        # both diverged: no harm, no divergence counted
        4: {"dsmc": _run(0, outcome="diverged"), "ctc-pid": _run(0, outcome="diverged")},
        # fault-free: k̂ 0.95-1.02 (within 10 %), steady 3x ctc-pid's (not within 2x)
        5: {"dsmc": _run(0.002, fault="none", k=(0.95, 1.02), steady=(0.003,), success=True),
            "ctc-pid": _run(0.002, fault="none", steady=(0.001,), success=True)},
        # fault-free: k̂ at the lower bound
        6: {"dsmc": _run(0.002, fault="none", k=(0.05, 1.0)), "ctc-pid": _run(0.002, fault="none")},
    }


def test_the_do_no_harm_rule_and_divergences():
    _, out = gen.table(_samples())
    assert out["samples"] == 7
    assert out["no_harm"]["dsmc vs ctc-pid"] == 5                       # samples 0, 2, 4, 5, 6
    assert out["diverged_where_base_did_not"]["dsmc vs ctc-pid"] == 1   # sample 3 only


def test_the_healthy_arm_rows():
    _, out = gen.table(_samples())
    assert out["fault_free"] == 2
    assert out["steady_ok"] == 1          # sample 6 (equal steady errors); not sample 5 (3x)
    assert out["k_ok"] == 1 and out["k_at_bound"] == 1
    assert abs(out["k_max_deviation"] - 0.95) < 1e-12


def test_the_breakdowns_are_printed():
    md, _ = gen.table(_samples())
    assert "| loss | 5 | 3/5 = 60.0 % | 1 |" in md                 # samples 0-4: 0, 2, 4 without harm
    assert "| none | 2 | 2/2 = 100.0 % | 0 |" in md
    assert "| 0 / 0 | 2 | 1/2 = 50.0 % | 1/2 = 50.0 % | 1 |" in md
    assert "| dsmc | 0/5 = 0.0 % | 1/2 = 50.0 % |" in md


def test_rows_of_the_diagnosis_say_nothing_without_its_runs():
    md, out = gen.table(_samples())
    assert out["samples_with_diagnosis"] == 0
    assert "| healthy joints abandoned by dsmc+diag (runs; joints) | 0 | – |" in md
    assert "| sensor faults with an actuator accommodation (dsmc+diag) | never | – |" in md


def test_abandoned_joints_are_counted_as_runs_and_as_joints():
    """The verdict's healthy_abandoned is a count of joints (a table cell "2" is two)."""
    samples = _samples()
    for s, lost in ((0, "2"), (1, "1"), (2, "0"), (3, "")):
        samples[s]["dsmc+diag"] = dict(_run(0.03), healthy_abandoned=lost)
    # classified lost at the end: counted unless the run's faults excuse the joint
    samples[0]["dsmc+diag"]["metrics"] = dict(samples[0]["dsmc+diag"]["metrics"], lost_joints=["joint1"])
    samples[1]["dsmc+diag"]["metrics"] = dict(samples[1]["dsmc+diag"]["metrics"], lost_joints=["joint2"])
    samples[1]["dsmc+diag"]["excluded_joints"] = "joint2"
    md, out = gen.table(samples)
    assert out["samples_with_diagnosis"] == 4
    assert out["abandoned"] == 2 and out["abandoned_joints"] == 3
    assert out["classified_lost"] == 1
    assert "| healthy joints abandoned by dsmc+diag (runs; joints) | 0 | 2 runs; 3 joints |" in md
