"""Paired campaigns, fault-free samples, the size bound and the summary's statistics
(issue 20 §2, issue 22 items 4 and 18)."""

from __future__ import annotations

import math
import re
import time

import pytest

from dsmc_pin.campaigns import Campaign, load_campaign, read_results, run_campaign
from dsmc_pin.campaigns.spec import EXPANSION_VERSION, MAX_SCENARIOS
from dsmc_pin.campaigns.summary import (
    mcnemar_exact,
    paired_table,
    statistics,
    value_labels,
    verdict_frame,
    wilson_interval,
)
from dsmc_pin.cli import main
from dsmc_pin.errors import ScenarioError

pd = pytest.importorskip("pandas")

BASE = {"scenario": "paper-fault-free", "duration": 2.0, "dt": 0.002,
        "sensors": {"q_std": 1e-4}, "disturbance": {"type": "random", "std": 0.5, "hold": 0.01},
        "metrics": {"steady_from": 0.5}}
FAULT = {"type": {"choice": ["loss", "stuck", "none"]}, "joint": [0, 1], "onset": {"uniform": [0.8, 1.2]},
         "factor": {"uniform": [0.2, 0.8]}, "torque": {"uniform": [-3.0, 3.0]}}
CONTROLLERS = [{"name": "dsmc"}, {"name": "ctc-pid"}]


def _paired(samples=4, **kw):
    vary = {"controller_arm.mass_scale": {"choice": [[1.0, 1.0], [1.05, 1.05]]},
            "controller": {"choice": CONTROLLERS}}
    return Campaign(BASE, FAULT, vary, mode="random", samples=samples, seed=11, pair=["controller"],
                    name="paired", **kw)


def _without_name(spec: dict) -> dict:
    return {k: v for k, v in spec.items() if k not in ("name", "controller")}


# ---------------------------------------------------------------------------- the paired design
def test_every_sample_runs_once_per_paired_value_with_the_same_seed_and_draws():
    camp = _paired(samples=4)
    planned = camp.scenarios()
    assert camp.count == len(planned) == 8 and camp.sample_count == 4 and camp.pairs == 2
    assert [p.index for p in planned] == list(range(8))
    assert [p.sample for p in planned] == [0, 0, 1, 1, 2, 2, 3, 3]
    for s in range(4):
        a, b = planned[2 * s], planned[2 * s + 1]
        assert a.params["sample"] == b.params["sample"] == s
        assert (a.params["controller"], b.params["controller"]) == ({"name": "dsmc"}, {"name": "ctc-pid"})
        assert a.seed == b.seed
        # the two runs differ in the controller alone (and the name): same faults, noise and disturbance seeds
        assert _without_name(a.spec) == _without_name(b.spec)
    assert len({planned[2 * s].seed for s in range(4)}) == 4        # samples differ from each other


def test_the_paired_axis_is_not_drawn_so_the_other_draws_match_the_unpaired_campaign():
    paired = _paired(samples=5).scenarios()
    vary = {"controller_arm.mass_scale": {"choice": [[1.0, 1.0], [1.05, 1.05]]}}
    alone = Campaign(BASE, FAULT, vary, mode="random", samples=5, seed=11, name="paired").scenarios()
    for p in paired:
        q = alone[p.sample]
        assert {k: v for k, v in p.params.items() if k not in ("sample", "controller")} == q.params
        assert p.seed == q.seed == alone[p.sample].seed
    # and a longer campaign starts with the same samples
    longer = _paired(samples=9).scenarios()
    assert [(p.params, p.seed) for p in longer[:10]] == [(p.params, p.seed) for p in paired]


def test_grid_pairing_seeds_by_the_grid_point():
    camp = Campaign(BASE, {"type": "loss", "joint": 1, "onset": 1.0, "factor": [0.3, 0.6]},
                    {"controller": CONTROLLERS, "disturbance.scale": [1.0, 2.0]}, pair=["controller"], seed=3)
    planned = camp.scenarios()
    assert camp.count == 8 and camp.sample_count == 4
    assert [p.sample for p in planned] == [0, 0, 1, 1, 2, 2, 3, 3]
    assert all(planned[2 * s].seed == planned[2 * s + 1].seed for s in range(4))
    assert camp.columns[0] == "sample"
    assert "paired on controller (2 values)" in camp.describe()


def test_the_expansion_version_and_the_pair_are_part_of_the_identity():
    camp = _paired()
    ident = camp.identity()
    assert ident["expansion"] == EXPANSION_VERSION == 2 and ident["pair"] == ["controller"]
    unpaired = Campaign(BASE, FAULT, {"controller_arm.mass_scale": {"choice": [[1.0, 1.0], [1.05, 1.05]]},
                                      "controller": {"choice": CONTROLLERS}}, mode="random", samples=4, seed=11,
                        name="paired")
    assert unpaired.identity_hash() != camp.identity_hash()


@pytest.mark.parametrize("pair, vary, message", [
    (["disturbance.scale"], {"controller": {"choice": CONTROLLERS}}, "not a [vary] key"),
    (["controller_arm.mass_scale"], {"controller_arm.mass_scale": {"uniform": [0.9, 1.1]}}, "must be a list"),
    (["seed"], {"seed": [1, 2]}, "cannot name 'seed'"),
    (["controller", "controller"], {"controller": {"choice": CONTROLLERS}}, "twice"),
])
def test_bad_pairs_are_refused(pair, vary, message):
    with pytest.raises(ScenarioError, match=re.escape(message)):
        Campaign(BASE, None, vary, mode="random", samples=2, pair=pair)


def test_pair_is_typed_in_the_campaign_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('pair = "controller"\n[vary]\ncontroller = [{name = "dsmc"}]\n')
    with pytest.raises(ScenarioError, match="pair"):
        load_campaign(path)


def test_variants_set_several_keys_and_are_labelled():
    vary = {"controller": {"variants": {
        "dsmc+diag": {"controller": {"name": "dsmc"}, "diagnosis": {"enabled": True, "accommodate": True}},
        "dsmc": {"controller": {"name": "dsmc"}},
        "ctc-pid": {"controller": {"name": "ctc-pid"}}}}}
    camp = Campaign(BASE, {"type": "loss", "joint": 1, "onset": 1.0, "factor": 0.0}, vary, pair=["controller"])
    planned = camp.scenarios()
    assert [p.params["controller"] for p in planned] == ["dsmc+diag", "dsmc", "ctc-pid"]
    assert planned[0].spec["diagnosis"] == {"enabled": True, "accommodate": True}
    assert "diagnosis" not in planned[1].spec and planned[2].spec["controller"] == {"name": "ctc-pid"}
    # a batch shares one diagnosis setting: the two dsmc variants are separate batch groups
    assert len({p.group for p in planned}) == 3
    with pytest.raises(ScenarioError, match="cannot set 'seed'"):
        Campaign(BASE, None, {"v": {"variants": {"a": {"seed": 3}}}}, pair=["v"])
    with pytest.raises(ScenarioError, match="non-empty table"):
        Campaign(BASE, None, {"v": {"variants": {"a": 3}}}, pair=["v"])


# ---------------------------------------------------------------------------- fault-free samples
def test_fault_type_none_adds_fault_free_scenarios():
    camp = Campaign(BASE, {"type": ["none", "loss"], "joint": 1, "onset": 1.0, "factor": [0.3, 0.6]},
                    {"disturbance.scale": [1.0, 2.0]})
    planned = camp.scenarios()
    assert camp.count == len(planned) == 2 * (1 + 2)
    free = [p for p in planned if p.params["fault.type"] == "none"]
    assert len(free) == 2 and all("faults" not in p.spec or p.spec["faults"] == [] for p in free)
    assert all(p.fault_index is None and "fault.factor" not in p.params for p in free)
    assert "none 1" in camp.describe()
    drawn = _paired(samples=30).scenarios()
    assert any(p.params["fault.type"] == "none" for p in drawn)


def test_fault_type_none_alone_needs_no_joint_or_onset():
    camp = Campaign(BASE, {"type": "none"}, {"disturbance.scale": [1.0, 2.0]})
    assert camp.count == 2 and all(not p.spec.get("faults") for p in camp.scenarios())


# ---------------------------------------------------------------------------- issue 22 item 18
def test_a_fault_key_of_no_type_lists_only_real_keys():
    with pytest.raises(ScenarioError) as exc:
        Campaign(BASE, {"type": "loss", "joint": 1, "onset": 1.0, "torque": 2.0})
    text = str(exc.value)
    assert "'torque' applies to none" in text and "'factor'" in text and "'floor'" in text
    assert "'kind'" not in text and "'role'" not in text
    # and kind / role themselves are refused here, not by the scenario later
    for key in ("kind", "role"):
        with pytest.raises(ScenarioError, match=f"key '{key}' applies to none"):
            Campaign(BASE, {"type": "loss", "joint": 1, "onset": 1.0, key: "loss"})


# ---------------------------------------------------------------------------- issue 22 item 4
@pytest.mark.parametrize("text, count", [
    ("\n".join(["[vary]"] + [f'"disturbance.offset_{i}" = [{", ".join(str(j) for j in range(10))}]'
                              for i in range(10)]), "10,000,000,000"),
    ('mode = "random"\nsamples = 1000000000\n[vary]\n"disturbance.scale" = {uniform = [0.0, 1.0]}',
     "1,000,000,000"),
    ('[vary]\n"disturbance.scale" = {linspace = [0.0, 1.0, 10000000000]}', "10,000,000,000 points"),
])
def test_huge_campaigns_are_refused_at_once_with_their_size(tmp_path, capsys, text, count):
    path = tmp_path / "huge.toml"
    path.write_text(text + "\n")
    t0 = time.perf_counter()
    assert main(["campaign", str(path), "--dry-run"]) == 2
    assert time.perf_counter() - t0 < 10.0
    err = capsys.readouterr().err
    assert count in err and f"{MAX_SCENARIOS:,}" in err and "Traceback" not in err


def test_a_campaign_at_the_bound_is_counted_without_enumerating():
    camp = Campaign(BASE, None, {"disturbance.scale": {"uniform": [0.0, 1.0]}}, mode="random",
                    samples=MAX_SCENARIOS)
    assert camp.count == MAX_SCENARIOS and camp._planned is None


# ---------------------------------------------------------------------------- statistics
def test_wilson_interval_closed_forms():
    # k = 0: the upper end is z²/(n + z²); k = n mirrors it
    z = 1.959963984540054
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z * z / (10 + z * z), rel=1e-12)
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0, abs=1e-15) and lo == pytest.approx(10 / (10 + z * z), rel=1e-12)
    lo, hi = wilson_interval(5, 10)           # symmetric about 1/2
    assert lo + hi == pytest.approx(1.0) and lo == pytest.approx(0.236593, abs=1e-6)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def _binomial_two_sided(b: int, c: int) -> float:
    """Exact two-sided binomial test at p = 1/2 by enumeration: the outcomes no more likely than b."""
    m = b + c
    probs = [math.comb(m, i) / 2 ** m for i in range(m + 1)]
    return min(1.0, sum(p for p in probs if p <= probs[b] * (1 + 1e-12)))


@pytest.mark.parametrize("b, c", [(0, 0), (0, 6), (1, 9), (3, 3), (7, 2), (0, 1), (12, 30)])
def test_mcnemar_exact_equals_the_binomial_test_by_enumeration(b, c):
    assert mcnemar_exact(b, c) == pytest.approx(_binomial_two_sided(b, c), rel=1e-12)
    assert mcnemar_exact(b, c) == mcnemar_exact(c, b)
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 64)


def test_paired_table_counts_wins_losses_ties_on_shared_samples():
    frame = pd.DataFrame({
        "sample": [0, 0, 1, 1, 2, 2, 3, 3, 4],
        "controller": ["a", "b"] * 4 + ["a"],
        "fault": ["loss"] * 9,
        "success": [True, False, True, True, False, True, True, False, True],
    })
    t = paired_table(frame)
    row = t.iloc[0]
    assert (row["first"], row["second"], row["n"]) == ("a", "b", 4)      # sample 4 has no b
    assert (row["wins"], row["losses"], row["ties"]) == (2, 1, 1)
    assert row["mcnemar_p"] == pytest.approx(mcnemar_exact(2, 1))
    assert row["difference"] == pytest.approx(0.25)


def test_value_labels_name_controller_tables():
    assert value_labels([{"name": "dsmc"}, {"name": "tde"}]) == ["dsmc", "tde"]
    both = value_labels([{"name": "dsmc"}, {"name": "dsmc", "gains": {"rho1": 40}}])
    assert both[0] == "dsmc" and both[1].startswith("dsmc ") and "rho1" in both[1]
    assert value_labels(['{"name": "tde"}', "dsmc+diag"]) == ["tde", "dsmc+diag"]


# ---------------------------------------------------------------------------- end to end
def test_a_paired_campaign_runs_records_its_pairs_and_prints_paired_statistics(tmp_path):
    camp = _paired(samples=3)
    out = tmp_path / "paired"
    with open(tmp_path / "summary.log", "w") as stream:
        run = run_campaign(camp, out, workers=0, progress=False, stdout=stream)
    assert run.complete
    log = read_results(out)
    rows = sorted(log.values(), key=lambda r: r["index"])
    assert [r["params"]["sample"] for r in rows] == [0, 0, 1, 1, 2, 2]
    assert [r["params"]["controller"]["name"] for r in rows] == ["dsmc", "ctc-pid"] * 3
    assert all(rows[2 * s]["seed"] == rows[2 * s + 1]["seed"] for s in range(3))
    table = pd.read_parquet(out / "results.parquet")
    assert list(table["sample"]) == [0, 0, 1, 1, 2, 2]
    for col in ("success", "verdict", "healthy_abandoned", "worst_final_error", "torque_tv", "excluded_joints"):
        assert col in table.columns, col
    stats = run.summary.statistics
    assert set(stats["by_fault"]["controller"]) == {"dsmc", "ctc-pid"}
    if stats["paired"] is not None:
        p = stats["paired"].iloc[0]
        assert p["wins"] + p["losses"] + p["ties"] == p["n"]
    text = (out / "summary.txt").read_text()
    assert "success per controller" in text or "fault-free baseline per controller" in text
    assert "95% CI" in text


def test_statistics_separate_fault_free_rows_and_leave_them_out_of_all_faults():
    rows = []
    for s in range(4):
        for ctrl, ok in (("x", True), ("y", s % 2 == 0)):
            rows.append({"sample": s, "controller": ctrl, "fault.type": "none" if s == 0 else "loss",
                         "outcome": "ok", "success": ok, "healthy_abandoned": 0, "worst_final_error": 0.001,
                         "torque_tv": 10.0})
    stats = statistics(verdict_frame(rows, ["controller"]))
    free = stats["fault_free"].set_index("controller")
    assert free.loc["x", "n"] == 1 and free.loc["y", "successes"] == 1
    overall = stats["overall"].set_index("controller")
    assert overall.loc["x", "n"] == 3 and overall.loc["y", "successes"] == 1     # samples 1..3: only s = 2
    assert stats["paired"].iloc[0]["wins"] == 2 and stats["paired"].iloc[0]["ties"] == 1
