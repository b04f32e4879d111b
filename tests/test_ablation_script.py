"""scripts/ablation.py's layer table (issue 20 §4) on a small hand-made frame (no simulation):
wins belong to the controller *with* the layer, whichever order the controllers ran in."""

from __future__ import annotations

import pytest
from helpers import load_script

pd = pytest.importorskip("pandas")



ablation = load_script("ablation")


def _frame(order: list[str]):
    """Samples 0-4: 0 fault-free; "with" succeeds on 1, 2 (partial loss, drift), "without" on
    3 (bias) only, both on 4 (bias); the rows in the given controller order."""
    ok = {"with": {0: True, 1: True, 2: True, 3: False, 4: True},
          "without": {0: True, 1: False, 2: False, 3: True, 4: True}}
    fault = {0: "fault-free", 1: "partial loss", 2: "drift", 3: "bias", 4: "bias"}
    rows = [{"sample": s, "controller": c, "fault": fault[s], "success": ok[c][s]} for s in range(5) for c in order]
    return pd.DataFrame(rows)


@pytest.mark.parametrize("order", [["without", "with"], ["with", "without"]])
def test_layer_table_counts_wins_for_the_controller_with_the_layer(order):
    _, numbers = ablation.layer_table(_frame(order), [("without", "with", "the layer")])
    (row,) = numbers
    assert (row["n"], row["wins"], row["losses"], row["ties"]) == (4, 2, 1, 1)   # the fault-free sample left out
    assert row["difference"] == pytest.approx(0.25)
    assert row["wins_by_fault"] == "partial loss 1, drift 1" and row["losses_by_fault"] == "bias 1"
    assert row["mcnemar_p"] == pytest.approx(1.0)     # 2 against 1 discordant: min(1, 2 · 4/8)


def test_a_layer_whose_controllers_did_not_run_is_left_out():
    _, numbers = ablation.layer_table(_frame(["without", "with"]), [("without", "absent", "x")])
    assert numbers == []
