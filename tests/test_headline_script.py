"""scripts/headline.py's tuned-vs-default comparison and its sample selection (issue 20 §3, §5),
on small hand-made tables (no simulation)."""

from __future__ import annotations

import pytest
from helpers import load_script

pd = pytest.importorskip("pandas")



headline = load_script("headline")
IDENTITY = {"pair": ["controller"], "vary": {"controller": {}, "controller_arm.mass_scale": {}}}


def _run(successes: dict[int, bool], onset_of_3: float = 5.0):
    """One controller "c" on samples 0-3: 0 fault-free, 1-3 faulted; (frame, identity, table)."""
    table = pd.DataFrame({"sample": [0, 1, 2, 3], "seed": [10, 11, 12, 13],
                          "fault.type": ["none", "loss", "bias", "loss"],
                          "fault.onset": [float("nan"), 4.5, 6.0, onset_of_3],
                          "controller_arm.mass_scale": ["[1.0, 1.0]"] * 4, "controller": ["c"] * 4})
    frame = pd.DataFrame({"sample": [0, 1, 2, 3], "controller": ["c"] * 4,
                          "fault": ["fault-free", "partial loss", "bias", "partial loss"],
                          "success": [successes[s] for s in range(4)], "torque_tv": [1.0, 2.0, 3.0, 4.0]})
    return frame, IDENTITY, table


def test_comparison_counts_each_gain_set_and_the_paired_wins_and_losses():
    default = _run({0: False, 1: True, 2: True, 3: False})
    tuned = _run({0: True, 1: False, 2: True, 3: True})
    r = headline.comparison(tuned, default).iloc[0]
    assert (r["default_successes"], r["default_n"], r["tuned_successes"], r["tuned_n"]) == (2, 3, 2, 3)
    assert (r["wins"], r["losses"], r["paired_n"]) == (1, 1, 3)   # sample 3 only tuned, sample 1 only default
    assert (r["default_free_successes"], r["tuned_free_successes"], r["tuned_free_n"]) == (0, 1, 1)
    assert r["mcnemar_p"] == 1.0
    assert r["default_ci95_low"] < 2 / 3 < r["default_ci95_high"]
    assert r["tuned_tv_median"] == 3.0                              # faulted samples 1-3


def test_comparison_refuses_runs_of_other_samples():
    with pytest.raises(ValueError, match="same samples"):
        headline.comparison(_run({s: True for s in range(4)}, onset_of_3=6.5), _run({s: True for s in range(4)}))


def test_samples_are_a_start_stop_range():
    assert headline.parse_samples("150:600") == range(150, 600)
    for bad in ("600:150", "5:5", "150", "a:b"):
        with pytest.raises(ValueError, match="START:STOP"):
            headline.parse_samples(bad)
