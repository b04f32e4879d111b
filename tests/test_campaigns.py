"""Fault campaigns: expansion, validation, local runs, durability and resume.

The campaigns here run 1-7 s of simulated time at dt = 2 ms, so the whole module
takes about a minute.  Results are compared between runs on every column but
``wall_time_s`` (the only machine-dependent one).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w
from helpers import default_sigint

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from dsmc_pin.campaigns import (
    Campaign,
    load_campaign,
    read_results,
    read_table,
    run_campaign,
)
from dsmc_pin.campaigns.runner import make_chunks, make_executor, run_chunk
from dsmc_pin.campaigns.spec import batch_group_key, scenario_seed
from dsmc_pin.campaigns.store import NONDETERMINISTIC_COLUMNS, deterministic_view
from dsmc_pin.cli import main
from dsmc_pin.errors import ScenarioError
from dsmc_pin.faults import FAULT_TYPES
from dsmc_pin.scenarios import Scenario, load_scenario

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "campaigns" / "smoke.toml"

TINY = """
name = "tiny"
seed = 5
[base]
scenario = "paper-fault-free"
duration = 1.0
dt = 0.002
[fault]
type = "loss"
joint = 1
onset = 0.5
factor = [0.2, 0.8]
[run]
chunk_size = 2
"""


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["DSMC_PIN_THREADS"] = "1"
    return env


def _campaign_cmd(*args):
    return [sys.executable, "-m", "dsmc_pin.cli", "campaign", *map(str, args)]


def _table(out_dir):
    return deterministic_view(read_table(Path(out_dir) / "results.csv"))


@pytest.fixture(scope="module")
def smoke_reference(tmp_path_factory):
    """The smoke campaign run once in this process (workers=0): the reference table."""
    out = tmp_path_factory.mktemp("smoke-ref")
    run = run_campaign(load_campaign(SMOKE), out, workers=0, progress=False)
    assert run.complete
    return out


# ---------------------------------------------------------------------------- TOML (tomli-w)
def test_every_builtin_scenario_round_trips_through_toml():
    from dsmc_pin.scenarios import BUILTIN_SCENARIOS

    for make in BUILTIN_SCENARIOS.values():
        spec = make()
        assert tomllib.loads(tomli_w.dumps(spec)) == spec


# ---------------------------------------------------------------------------- expansion
def test_grid_count_order_and_fault_applicability():
    camp = Campaign.from_dict(tomllib.loads(SMOKE.read_text()), base_dir=SMOKE.parent)
    # loss and intermittent take factor (2 values), the others one fault each: 7 faults × 2 scales.
    assert camp.count == (2 + 1 + 1 + 2 + 1 + 1) * 2 == 16
    planned = camp.scenarios()
    assert len(planned) == camp.count
    assert [p.index for p in planned] == list(range(16))
    assert camp.columns == ["fault.type", "fault.factor", "disturbance.scale"]
    # product order: last axis fastest; types in the listed order
    assert [(p.params["fault.type"], p.params.get("fault.factor"), p.params["disturbance.scale"])
            for p in planned[:6]] == [("loss", 0.3, 1.0), ("loss", 0.3, 2.0), ("loss", 0.6, 1.0),
                                      ("loss", 0.6, 2.0), ("stuck", None, 1.0), ("stuck", None, 2.0)]
    for p in planned:
        fault = p.spec["faults"][p.fault_index]
        kind = p.params["fault.type"]
        assert fault["type"] == kind and fault["joint"] == 1 and fault["onset"] == 5.0
        assert set(fault) - {"type"} <= set(FAULT_TYPES[kind].__dataclass_fields__)
        assert p.spec["disturbance"]["scale"] == p.params["disturbance.scale"]
        assert p.seed == p.spec["seed"] == scenario_seed(1, p.index)
        assert p.key == Scenario(p.spec).key()
    assert planned[7].spec["faults"][0] == {"type": "bias", "joint": 1, "onset": 5.0, "bias": 5.0}
    assert len({p.key for p in planned}) == 16
    assert len({p.group for p in planned}) == 1   # only disturbances and faults vary: one batch group


def test_grid_axes_multiply_and_keep_base_faults():
    camp = Campaign({"scenario": "paper-fault", "duration": 2.0, "dt": 0.002,
                     "faults": [{"type": "loss", "joint": 0, "onset": 1.5, "factor": 0.6}]},
                    fault={"type": ["loss", "bias"], "joint": [0, 1], "onset": [0.5, 1.0], "factor": [0.1, 0.5, 0.9],
                           "bias": 2.0},
                    vary={"controller.gains.rho1": [30.0, 60.0], "sensor_noise.q_std": {"linspace": [0.0, 1e-4, 3]}})
    assert camp.count == (2 * 2 * 3 + 2 * 2) * 2 * 3 == 96
    planned = camp.scenarios()
    assert len(planned) == 96
    p = planned[0]
    assert p.fault_index == 1 and p.spec["faults"][0]["onset"] == 1.5   # the base fault stays first
    assert p.spec["controller"]["gains"]["rho1"] == 30.0 and p.spec["sensor_noise"]["q_std"] == 0.0
    assert {q.params["sensor_noise.q_std"] for q in planned} == {0.0, 5e-5, 1e-4}
    assert len({q.group for q in planned}) == 1   # gains and noise batch together


def test_a_variant_sets_the_faults_the_varied_fault_is_appended_to():
    """A [vary] variant may set ``faults`` (e.g. a second fault at once): the [fault]
    table's fault is appended to the variant's list, and "none" keeps only the variant's."""
    second = [{"type": "loss", "joint": 0, "onset": 1.5, "factor": 0.5}]
    camp = Campaign({"scenario": "paper-fault-free", "duration": 2.0, "dt": 0.002, "faults": []},
                    fault={"type": ["none", "bias"], "joint": 1, "onset": 1.0, "bias": 2.0},
                    vary={"second": {"variants": {"single": {"faults": []}, "double": {"faults": second}}}})
    by = {(p.params["fault.type"], p.params["second"]): p for p in camp.scenarios()}
    assert by[("bias", "single")].spec["faults"] == [{"type": "bias", "joint": 1, "onset": 1.0, "bias": 2.0}]
    assert by[("bias", "double")].spec["faults"] == second + [{"type": "bias", "joint": 1, "onset": 1.0, "bias": 2.0}]
    assert by[("bias", "double")].fault_index == 1
    assert by[("none", "double")].spec["faults"] == second and by[("none", "single")].spec["faults"] == []


def test_random_sampling_is_seeded_and_within_ranges():
    def make(seed, samples):
        return Campaign({"scenario": "paper-fault-free", "duration": 1.0, "dt": 0.002}, mode="random",
                        samples=samples, seed=seed,
                        fault={"type": {"choice": ["loss", "drift"]}, "joint": [0, 1], "onset": {"uniform": [0.2, 0.8]},
                               "factor": {"uniform": [0.1, 0.9]}, "rate": {"loguniform": [0.1, 10.0]}},
                        vary={"disturbance.scale": {"normal": [1.0, 0.1]},
                              "controller.gains.rho1": {"randint": [20, 40]}})

    a, b, c = make(3, 30), make(3, 30), make(4, 30)
    assert a.count == 30
    pa = [p.params for p in a.scenarios()]
    assert pa == [p.params for p in b.scenarios()]
    assert pa != [p.params for p in c.scenarios()]
    assert pa[:10] == [p.params for p in make(3, 10).scenarios()]   # sample i depends on (seed, i) only
    for p in pa:
        assert p["fault.type"] in ("loss", "drift") and p["fault.joint"] in (0, 1)
        assert 0.2 <= p["fault.onset"] < 0.8
        assert ("fault.factor" in p) == (p["fault.type"] == "loss")
        assert ("fault.rate" in p) == (p["fault.type"] == "drift")
        if "fault.rate" in p:
            assert 0.1 <= p["fault.rate"] <= 10.0
        assert isinstance(p["controller.gains.rho1"], int) and 20 <= p["controller.gains.rho1"] <= 40
    assert {p["fault.type"] for p in pa} == {"loss", "drift"}


def test_batch_group_key_and_chunks():
    base = load_scenario("paper-fault-free").spec
    k = batch_group_key(base)
    same = {**base, "controller": {"name": "dsmc", "gains": {"rho1": 10.0, "lam_e": [5.0, 6.0]}},
            "faults": [{"type": "loss", "joint": 0, "onset": 1.0}], "disturbance": {"type": "none"}, "q0": [0.1, 0.2]}
    assert batch_group_key(same) == k
    for change in ({"controller": {"name": "dsmc", "gains": {"adapt": False}}}, {"controller": {"name": "smc-sign"}},
                   {"controller_arm": {"mass_scale": [1.05, 1.05]}}, {"dt": 0.002}, {"duration": 3.0},
                   {"bounds": {"q_max": 5.0}}, {"integrator": "euler"}):
        assert batch_group_key({**base, **change}) != k, change
    camp = Campaign({"scenario": "paper-fault-free", "duration": 1.0, "dt": 0.002},
                    vary={"controller.name": ["dsmc", "ctc-pd"], "disturbance.scale": [0.5, 1.0, 1.5, 2.0, 2.5]},
                    run={"chunk_size": 3})
    planned = camp.scenarios()
    chunks = make_chunks(planned, 3, camp.base_dir)
    assert sorted(len(c) for c in chunks) == [2, 2, 3, 3]          # 5 per controller -> 3 + 2
    for c in chunks:
        assert len({p.group for p in c.items}) == 1


# ---------------------------------------------------------------------------- bad files
BAD = [
    ('colour = 1', "unknown key 'colour'"),
    ('seed = "x"', "seed must be an integer"),
    ('mode = "lattice"', "mode must be one of"),
    ('mode = "random"', "needs samples"),
    ('samples = 3', "samples is only for"),
    ('[fault]\ntype = "loss"\njoint = 1\nonset = 0.5\nfactor = []', "'factor' is an empty list"),
    ('[fault]\ntype = "loss"\njoint = 1\nonset = 0.5\nfactor = [0.5, 1.5]', "factor = 1.5"),
    ('[fault]\ntype = "loss"\njoint = 1\nonset = [0.5, 3.0]', "onset 3.0 s is outside the run"),
    ('[fault]\ntype = "loss"\njoint = 1\nonset = 0.5\ntorque = 2.0', "[fault] key 'torque' applies to none"),
    ('[fault]\ntype = ["loss", "melt"]\njoint = 1\nonset = 0.5', "type 'melt' is unknown"),
    ('[fault]\ntype = "loss"\njoint = 7\nonset = 0.5', "joint index 7"),
    ('[fault]\ntype = "loss"\nonset = 0.5', "[fault] needs 'joint'"),
    ('[fault]\ntype = "loss"\njoint = 1\nonset = {uniform = [0.1, 0.5]}', "needs mode = \"random\""),
    ('mode = "random"\nsamples = 2\n[vary]\n"disturbance.scale" = {uniform = [2.0, 1.0]}', "is impossible"),
    ('mode = "random"\nsamples = 2\n[vary]\n"disturbance.scale" = {gaussian = [2.0, 1.0]}', "not a known range"),
    ('[vary]\n"disturbance.scale" = 2.0', "is a single value"),
    ('[vary]\n"disturbance.scale" = []', "'disturbance.scale' is an empty list"),
    ('[vary]\n"disturbance.scal" = [1.0]', "unknown key 'disturbance.scal'"),
    ('[vary]\n"controller.gains.rho1" = [10.0, -1.0]', "rho1 must be > 0"),
    ('[vary]\n"fault.factor" = [0.1]', "vary the fault in the [fault] table"),
    ('[vary]\n"controller.name" = ["dsmc", "pid"]', "controller.name 'pid' is unknown"),
    ('[output]\nsave_trajectories = ["best:3"]', "save_trajectories entries"),
    ('[output]\nworst_by = "beauty"', "worst_by 'beauty'"),
    ('[run]\nchunk_size = 0', "chunk_size must be >= 1"),
    ('[base]\nscenario = "no-such-scenario"', "neither a built-in scenario"),
]


@pytest.mark.parametrize("extra, message", BAD, ids=[m for _, m in BAD])
def test_bad_campaign_files_are_rejected_naming_the_key(tmp_path, extra, message):
    head, _, tables = extra.partition("[")
    text = f'name = "bad"\n{head}\n'
    if "[base]" not in extra:
        text += '[base]\nscenario = "paper-fault-free"\nduration = 2.0\ndt = 0.002\n'
    text += ("[" + tables) if tables else ""
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_campaign(path).scenarios()
    assert message in str(info.value), str(info.value)
    assert "bad.toml" in str(info.value)


@pytest.mark.slow
def test_bad_campaign_cli_exits_2_before_any_work(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(TINY.replace("factor = [0.2, 0.8]", "factor = [0.2, 1.5]"))
    out = tmp_path / "out"
    assert main(["campaign", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "fault.factor = 1.5" in err and "must be in [0, 1]" in err
    assert not out.exists()


# ---------------------------------------------------------------------------- running
@pytest.mark.slow
def test_smoke_campaign_end_to_end(smoke_reference, tmp_path, capsys):
    out = tmp_path / "smoke"
    assert main(["campaign", str(SMOKE), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "16 scenarios" in printed.splitlines()[0]              # the count comes first
    rows = read_table(out / "results.csv")
    assert len(rows) == 16
    assert [int(r["index"]) for r in rows] == list(range(16))
    cols = set(rows[0])
    for c in ("index", "key", "seed", "fault.type", "fault.factor", "disturbance.scale", "outcome", "message",
              "fault_peak_error", "fault_recovery_time", "rms_error_joint1", "rms_error_joint2", "rms_error_max",
              "max_abs_torque_joint2", "k_hat_final_joint1", "steps", "wall_time_s", "success",
              "fault_joint_name"):
        assert c in cols, c
    assert not any(c.endswith(("_0", "_1")) for c in cols)       # joints by URDF name, not index
    assert {r["fault_joint_name"] for r in rows} == {"joint2"}     # joint = 1 in the file
    assert {r["outcome"] for r in rows} == {"ok"}
    # every fault the fault stage and the plant apply (the sensor and transmission faults
    # are run through the campaign path in tests/test_sensor_faults_backlash.py)
    actuator = {kind for kind, cls in FAULT_TYPES.items() if cls.role in ("gain", "bias", "override", "lock")}
    assert actuator and {r["fault.type"] for r in rows} == actuator
    stuck = [r for r in rows if r["fault.type"] == "stuck"]
    assert all(r["fault.factor"] == "" for r in stuck)            # not a stuck fault's parameter
    assert all(int(r["steps"]) == 3500 for r in rows)      # 7 s at 2 ms
    # same table whatever ran it: 2 local processes here, this process in the fixture
    assert _table(out) == _table(smoke_reference)
    # every JSON line is a complete row with its parameters and seed
    log = read_results(out)
    assert len(log) == 16 and all(r["params"] and isinstance(r["seed"], int) for r in log.values())
    # summary, plots and the worst cases as stand-alone scenario files
    assert "fault.type = stuck" in printed and "dsmc-pin simulate" in printed
    assert (out / "summary.txt").exists() and (out / "plots" / "success_rate.png").exists()
    assert (out / "plots" / "fault_metrics.png").exists()
    worst = sorted((out / "worst").glob("*.toml"))
    assert len(worst) == 3
    for w in worst:
        sc = load_scenario(w)
        assert sc.key() == w.stem        # the file is exactly the campaign's scenario
        assert f"dsmc-pin simulate {w}" in printed


@pytest.mark.slow
def test_table_is_readable_by_pandas(smoke_reference):
    pd = pytest.importorskip("pandas")
    df = pd.read_csv(smoke_reference / "results.csv")
    assert len(df) == 16 and df["outcome"].eq("ok").all()
    assert df["fault_peak_error"].dtype.kind == "f" and df.loc[df["fault.type"] == "stuck", "fault.factor"].isna().all()


def test_success_is_the_strict_rule_and_stuck_faults_fail(smoke_reference):
    out = smoke_reference
    summary = (out / "summary.txt").read_text()
    rows = read_table(out / "results.csv")
    log = read_results(out)
    for r in rows:   # the definition (dsmc_pin.verdict), from the raw metrics of every run
        raw = log[r["key"]]
        # stuck and locked on joint2 from 5 s act over the whole final second [6, 7), and the drift
        # (rate 1/s, floor 0) reaches k = 0 at 6 s: joint2 is not judged; a partial loss leaves it judged
        judged = [0] if r["fault.type"] in ("stuck", "locked", "drift") else [0, 1]
        final = raw["metrics"]["final_max_error"]
        strict = raw["outcome"] == "ok" and all(final[j] <= 0.01 for j in judged)
        assert r["success"] == str(strict), r["key"]
        assert r["excluded_joints"] == ("joint2" if judged == [0] else ""), r["key"]
    stuck = [r for r in rows if r["fault.type"] == "stuck"]
    # joint2 is excluded, but the stuck joint drags joint1 beyond the bound
    assert stuck and all(r["outcome"] == "ok" and r["success"] == "False" and r["fault_recovery_time"] == ""
                         and float(r["worst_final_error"]) > 0.01 for r in stuck)
    loss = [r for r in rows if r["fault.type"] == "loss"]
    assert all(r["success"] == "True" for r in loss)
    line = next(ln for ln in summary.splitlines() if ln.startswith("fault.type = stuck"))
    assert line.split()[3:8] == ["2", "2", "0", "0", "0%"]   # scenarios, ok, diverged, error, success
    share = sum(r["success"] == "True" for r in rows) / len(rows)
    total = next(ln for ln in summary.splitlines() if ln.startswith("all "))
    assert f"{100 * share:.0f}%" in total.split()
    assert "warning" not in summary and not load_campaign(SMOKE).startup_warnings()   # onsets after start-up


@pytest.mark.slow
def test_same_table_for_one_and_two_workers(smoke_reference, tmp_path):
    out = tmp_path / "w1"
    assert main(["campaign", str(SMOKE), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert _table(out) == _table(smoke_reference)
    assert "wall_time_s" in NONDETERMINISTIC_COLUMNS


def test_rerun_skips_finished_scenarios(smoke_reference, capsys):
    before = (smoke_reference / "results.jsonl").read_bytes()
    run = run_campaign(load_campaign(SMOKE), smoke_reference, workers=0, progress=False, summary=False)
    assert run.complete and run.ran == 0
    assert "all 16 scenarios already done" in capsys.readouterr().out
    assert (smoke_reference / "results.jsonl").read_bytes() == before


@pytest.mark.slow
def test_diverging_and_raising_scenarios_are_recorded_and_the_rest_completes(tmp_path, monkeypatch):
    from dsmc_pin import simulation

    camp = Campaign({"scenario": "paper-fault-free", "duration": 1.0, "dt": 0.002},
                    vary={"disturbance.scale": [1.0, 1e7, 0.5, 2.0]}, run={"chunk_size": 4}, name="div")
    real = simulation.simulate_batch

    def flaky(plant, cases, opts, threads=None):  # scenario 3 makes any batch holding it raise
        if any(c.meta["scenario_name"] == "div-00003" for c in cases):
            raise RuntimeError("boom in the engine")
        return real(plant, cases, opts, threads)

    monkeypatch.setattr(simulation, "simulate_batch", flaky)
    run = run_campaign(camp, tmp_path / "div", workers=0, progress=False)
    assert run.complete and run.counts == {"ok": 2, "diverged": 1, "error": 1}
    rows = read_table(tmp_path / "div" / "results.csv")
    assert [r["outcome"] for r in rows] == ["ok", "diverged", "ok", "error"]
    assert "exceeded v_max" in rows[1]["message"] and float(rows[1]["diverged_time"]) > 0
    assert rows[3]["message"] == "RuntimeError: boom in the engine" and rows[3]["rms_error_joint1"] == ""
    # the scenarios that fell back to single runs have the same numbers as in a clean batch
    monkeypatch.setattr(simulation, "simulate_batch", real)
    clean = run_campaign(camp, tmp_path / "clean", workers=0, progress=False, summary=False)
    assert clean.counts == {"ok": 3, "diverged": 1, "error": 0}
    ref = read_table(tmp_path / "clean" / "results.csv")
    for i in (0, 2):
        assert float(rows[i]["rms_error_joint1"]) == pytest.approx(float(ref[i]["rms_error_joint1"]), rel=1e-12)
    assert "1 scenarios raised errors" in (tmp_path / "div" / "summary.txt").read_text()


@pytest.mark.slow
def test_run_chunk_records_a_scenario_that_fails_to_build():
    camp = load_campaign(SMOKE)
    chunk = make_chunks(camp.scenarios(), 2, camp.base_dir)[0]
    payload = chunk.payload()
    index, key, spec = payload["scenarios"][1]
    payload["scenarios"][1] = (index, key, {**spec, "dt": -1.0})
    rows = run_chunk(payload)["rows"]
    assert rows[0]["outcome"] == "ok" and rows[1]["outcome"] == "error" and "dt" in rows[1]["message"]


@pytest.mark.slow
def test_changed_campaign_is_refused_unless_restart(tmp_path, capsys):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "out"
    assert main(["campaign", str(path), "--out", str(out), "--workers", "0", "--no-progress"]) == 0
    stored = json.loads((out / "campaign.json").read_text())
    assert stored["scenarios"] == 2 and (out / "campaign.toml").read_text() == TINY
    # output and run settings do not change the table: accepted
    path.write_text(TINY + '[output]\nworst = 1\n')
    assert main(["campaign", str(path), "--out", str(out), "--workers", "0", "--no-progress"]) == 0
    path.write_text(TINY.replace("factor = [0.2, 0.8]", "factor = [0.2, 0.4, 0.8]"))
    capsys.readouterr()
    assert main(["campaign", str(path), "--out", str(out), "--workers", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "holds results of a different campaign" in err and "changed: fault" in err and "--restart" in err
    assert len(read_table(out / "results.csv")) == 2   # untouched
    assert main(["campaign", str(path), "--out", str(out), "--workers", "0", "--no-progress", "--restart"]) == 0
    rows = read_table(out / "results.csv")
    assert [r["fault.factor"] for r in rows] == ["0.2", "0.4", "0.8"]
    assert len(read_results(out)) == 3


def test_dry_run_counts_and_validates_without_running(tmp_path, capsys):
    out = tmp_path / "dry"
    assert main(["campaign", str(SMOKE), "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "16 scenarios" in text and "8 chunks" in text and not out.exists()


@pytest.mark.parametrize("name", ["fault-tolerance", "monte-carlo", "smoke"])
@pytest.mark.slow
def test_bundled_campaigns_expand_and_validate(name):
    camp = load_campaign(REPO / "campaigns" / f"{name}.toml")
    planned = camp.scenarios()
    assert len(planned) == camp.count > 0


@pytest.mark.slow
def test_monte_carlo_batch_runs(tmp_path):
    """Random noise, gains and faults vary inside one batch (a shortened monte-carlo.toml)."""
    data = tomllib.loads((REPO / "campaigns" / "monte-carlo.toml").read_text())
    data["samples"] = 6
    data["base"].update(duration=0.6, dt=0.002)
    data["fault"]["onset"] = {"uniform": [0.2, 0.4]}
    data["vary"]["controller_arm.mass_scale"] = [[1.0, 1.0]]
    data["output"] = {"worst": 1}
    run = run_campaign(Campaign.from_dict(data, base_dir=REPO / "campaigns"), tmp_path / "mc", workers=0,
                       progress=False)
    assert run.complete and run.counts["ok"] == 6
    rows = read_table(tmp_path / "mc" / "results.csv")
    assert len({r["sensor_noise.q_std"] for r in rows}) == 6 and all(r["fault_peak_error"] for r in rows)


# ---------------------------------------------------------------------------- durability
@pytest.fixture
def smoke_no_plots(tmp_path):
    """smoke.toml without plots (same scenarios: [output] is not part of the identity)."""
    path = tmp_path / "smoke.toml"
    path.write_text(SMOKE.read_text().replace("[output]\n", "[output]\nplots = false\n"))
    assert load_campaign(path).identity_hash() == load_campaign(SMOKE).identity_hash()
    return path


def _wait_for_lines(path: Path, proc, at_least: int, timeout: float = 600.0) -> int:
    """Wait until ``path`` has ``at_least`` lines (a wait bound, not a speed claim: a child
    on a fresh install compiles its kernels first, over a minute on CI's 2 cores)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        n = path.read_bytes().count(b"\n") if path.exists() else 0
        if n >= at_least:
            return n
        if proc.poll() is not None:
            pytest.fail(f"the campaign ended (rc {proc.returncode}) before {at_least} results were written:\n"
                        f"{proc.stderr.read() if proc.stderr else ''}")
        time.sleep(0.02)
    pytest.fail(f"no {at_least} results in {path} after {timeout} s")


@pytest.mark.slow
def test_resume_after_sigkill_gives_the_uninterrupted_table(smoke_reference, smoke_no_plots, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(_campaign_cmd(smoke_no_plots, "--out", out, "--workers", "1", "--no-progress"), env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                preexec_fn=default_sigint)
    try:
        _wait_for_lines(out / "results.jsonl", proc, 2)
        os.killpg(proc.pid, signal.SIGKILL)   # the campaign process and its worker, no clean-up
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    partial = read_results(out)
    assert 2 <= len(partial) < 16, "the kill came too late to test resuming"
    assert not (out / "results.csv").exists()
    # a line cut short by the crash is dropped when resuming
    with open(out / "results.jsonl", "ab") as fh:
        fh.write(b'{"index": 13, "key": "abc')
    run = run_campaign(load_campaign(SMOKE), out, workers=2, progress=False, summary=False)
    assert run.complete and run.ran == 16 - len(partial)
    assert _table(out) == _table(smoke_reference)
    assert len((out / "results.jsonl").read_text().splitlines()) == 16


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc to find the pool workers")
def test_ctrl_c_then_killed_parent_then_resume(smoke_reference, smoke_no_plots, tmp_path):
    # 1. Ctrl-C (SIGINT to the whole process group, as a terminal sends it): a clean stop.
    # A run that completes every scenario before the signal lands (rc 0, all 16 saved) is a
    # lost race, not a failure: it is tried again in a fresh folder, at most three times.
    for attempt in range(3):
        out = tmp_path / f"interrupted{attempt}"
        log = out / "results.jsonl"
        cmd = _campaign_cmd(smoke_no_plots, "--out", out, "--workers", "1", "--no-progress")
        proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True, preexec_fn=default_sigint)
        try:
            _wait_for_lines(log, proc, 2)
            os.killpg(proc.pid, signal.SIGINT)
            _, stderr = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        if not (proc.returncode == 0 and len(read_results(out)) == 16):
            break
    assert proc.returncode == 130 and "interrupted" in stderr and "resume" in stderr, (proc.returncode, stderr)
    n1 = len(read_results(out))
    assert 2 <= n1 < 16, f"{n1} results: the interrupt came too late"
    assert len(read_table(out / "results.csv")) == n1   # the partial table is written
    # 2. Resume, then SIGKILL the campaign process alone: its orphaned worker must exit by itself.
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=default_sigint)
    workers = []
    try:
        _wait_for_lines(log, proc, n1 + 1)
        workers = _pool_workers(proc.pid)
        proc.kill()
        proc.wait(10)
        deadline = time.time() + 15
        while any(_alive(w) for w in workers) and time.time() < deadline:
            time.sleep(0.1)
        assert workers and not any(_alive(w) for w in workers), "pool workers outlived the campaign process"
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
    n2 = len(read_results(out))
    assert n1 < n2 < 16, f"{n1} then {n2} results: the kill came too late"
    # 3. Resume to the end: the table of an uninterrupted run.
    run = run_campaign(load_campaign(SMOKE), out, workers=1, progress=False, summary=False)
    assert run.complete and run.ran == 16 - n2
    assert _table(out) == _table(smoke_reference)


def _pool_workers(pid: int) -> list[int]:
    """PIDs of the multiprocessing pool workers under process ``pid`` (not the resource tracker)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:   # threads and processes come and go while we look
            children = (task / "children").read_text().split()
        except OSError:
            continue
        for child in children:
            try:
                cmd = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            if b"spawn_main" in cmd and b"resource_tracker" not in cmd:
                out.append(int(child))
    return out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc to find the pool workers")
def test_killed_local_worker_is_replaced_and_nothing_is_lost(smoke_reference, smoke_no_plots, tmp_path):
    out = tmp_path / "worker-killed"
    proc = subprocess.Popen(_campaign_cmd(smoke_no_plots, "--out", out, "--workers", "2", "--no-progress"), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                preexec_fn=default_sigint)
    try:
        _wait_for_lines(out / "results.jsonl", proc, 1)
        victims = _pool_workers(proc.pid)
        assert victims, "no pool worker found"
        os.kill(victims[0], signal.SIGKILL)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, stderr
    assert "a worker process died" in stderr   # any worker death breaks the pool: it was noticed
    assert _table(out) == _table(smoke_reference)


def test_python_object_is_equivalent_to_the_toml_file():
    from_file = load_campaign(SMOKE)
    in_python = Campaign(
        {"scenario": "paper-fault-free", "duration": 7.0, "dt": 0.002},
        fault={"type": ["loss", "stuck", "bias", "intermittent", "drift", "locked"], "joint": 1, "onset": 5.0,
               "factor": [0.3, 0.6], "torque": 0.0, "bias": 5.0, "period": 0.2, "rate": 1.0},
        vary={"disturbance.scale": [1.0, 2.0]}, mode="grid", seed=1, name="smoke", run={"chunk_size": 2})
    assert in_python.identity_hash() == from_file.identity_hash()
    assert [p.key for p in in_python.scenarios()] == [p.key for p in from_file.scenarios()]
    # and back to TOML: the written campaign is the same campaign
    again = Campaign.from_dict(tomllib.loads(tomli_w.dumps(from_file.to_dict())), base_dir=SMOKE.parent)
    assert again.identity_hash() == from_file.identity_hash() and again.count == 16


def _task_crashing_on_3(payload):
    """Runs in a pool worker: dies (no exception, no goodbye) on any chunk holding scenario 3."""
    if any(index == 3 for index, _, _ in payload["scenarios"]):
        os._exit(1)
    return run_chunk(payload)


@pytest.mark.slow
def test_a_scenario_that_kills_its_worker_is_isolated_and_recorded(capfd):
    camp = Campaign({"scenario": "paper-fault-free", "duration": 0.2, "dt": 0.002},
                    vary={"disturbance.scale": [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]}, name="crash")
    chunks = make_chunks(camp.scenarios(), 3, camp.base_dir)     # [0 1 2] [3 4 5]
    results = {}
    ex = make_executor(2, max_attempts=2, task=_task_crashing_on_3)
    ex.execute(chunks, lambda c, res: results.update({r["index"]: r for r in res["rows"]}))
    assert sorted(results) == list(range(6))
    assert [results[i]["outcome"] for i in range(6)] == ["ok", "ok", "ok", "error", "ok", "ok"]
    assert "worker process died 2 times" in results[3]["message"]
    # in flight at the first failure; then [3 4 5] alone fails twice, [3] alone twice; [4], [5] pass
    assert ex.restarts == 5
    assert "a worker process died" in capfd.readouterr().err
