"""dsmc-pin tune (Optuna), gain(tune=...), and controller preset files (issue 20 §3)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dsmc_pin.campaigns import Campaign, load_campaign
from dsmc_pin.campaigns.tune import DEFAULT_SPAN, _select, objective_value, search_space
from dsmc_pin.cli import main
from dsmc_pin.controllers.base import ControllerParams, gain
from dsmc_pin.errors import DsmcError, ParameterError, ScenarioError
from dsmc_pin.scenarios import Scenario

TINY = textwrap.dedent("""\
    name = "tiny-tune"
    mode = "random"
    samples = 3
    seed = 5

    [base]
    scenario = "paper-fault-free"
    duration = 2.0
    dt = 0.005

    [base.metrics]
    steady_from = 0.2

    [fault]
    type = {choice = ["loss", "none"]}
    joint = [0, 1]
    onset = 0.5
    factor = {uniform = [0.3, 0.8]}

    [run]
    chunk_size = 8
    """)


# ---------------------------------------------------------------------------- gain(tune=...)
def test_gain_takes_a_validated_tuning_range_and_lists_it():
    @dataclasses.dataclass(frozen=True)
    class P(ControllerParams):
        kp: float = gain(10.0, ">0", tune=(1.0, 100.0))
        kd: float = gain(2.0, ">=0", tune=(0.0, 5.0))
        clamp: float = gain(50.0, ">0", tune=False)
        other: float = gain(3.0, ">0")

    assert P.tunable_gains() == {"kp": (1.0, 100.0), "kd": (0.0, 5.0)}
    for bad, msg in [((0.0, 1.0), "leaves the gain's rule"), ((2.0, 1.0), "lo < hi"), ((1.0, float("inf")), "finite"),
                     ("1:2", "lo < hi"), ((1.0,), "lo < hi")]:
        with pytest.raises(ParameterError, match=msg):
            gain(1.0, ">0", tune=bad)


def test_the_search_space_derives_ranges_from_defaults_where_none_is_declared():
    space = {g.name: g for g in search_space("paper-printed")}     # its gains declare no range
    # positive finite scalar defaults: [d / 4, 4 d], log-uniform
    assert space["rho1"].low == pytest.approx(3.0 / DEFAULT_SPAN) and space["rho1"].high == pytest.approx(12.0)
    assert space["rho1"].log and not space["rho1"].declared
    # the DSMC declares its ranges; inf (u_max), 0 (q_noise, latency) are never searched
    dsmc = {g.name: g for g in search_space("dsmc")}
    assert set(dsmc) == {"lam_e", "lam_s", "rho1", "rho2", "delta"} and all(g.declared for g in dsmc.values())
    assert (dsmc["rho1"].low, dsmc["rho1"].high) == (1.0, 300.0) and not dsmc["rho2"].log   # rho2 from 0: uniform
    smc = {g.name: g for g in search_space("smc-sat")}       # a preset: its own defaults
    assert smc and all(g.low < g.default < g.high for g in smc.values())
    with pytest.raises(DsmcError, match="unknown"):
        search_space("no-such-controller")


def test_a_controller_with_no_gain_to_tune_is_refused():
    from dsmc_pin.controllers import CONTROLLERS
    from dsmc_pin.controllers.base import Controller
    from dsmc_pin.controllers.registry import register_controller

    @dataclasses.dataclass(frozen=True)
    class NoGains(ControllerParams):
        offset: float = gain(0.0, "finite")
        clamp: float = gain(5.0, ">0", tune=False)

    @register_controller
    class Fixed(Controller):
        name = "test-fixed-gains"
        Params = NoGains

        def initial_state(self, q0, v0, period):
            return None

        def step(self, state, t, q, v, ref):
            raise NotImplementedError

    try:
        with pytest.raises(DsmcError, match="no gain to tune"):
            search_space("test-fixed-gains")
    finally:
        CONTROLLERS.unregister("test-fixed-gains")


def test_the_objective_is_lexicographic():
    n = 10
    # one more success beats any tie-break, even the worst against the best
    assert objective_value(6, n, 1e9) > objective_value(5, n, 0.0)
    # among equal successes, the smaller tie-break median wins
    assert objective_value(5, n, 10.0) > objective_value(5, n, 20.0)
    # a missing tie-break value (no run has it) adds nothing
    assert objective_value(5, n, float("inf")) == objective_value(5, n, float("nan")) == 0.5


# ---------------------------------------------------------------------------- presets
def _preset(path: Path, controller="ctc-pid", **gains) -> Path:
    body = "".join(f"{k} = {v!r}\n" for k, v in gains.items())
    path.write_text(f'controller = "{controller}"\n[gains]\n{body}')
    return path


def test_a_scenario_names_a_preset_relative_to_its_file(tmp_path):
    (tmp_path / "presets").mkdir()
    _preset(tmp_path / "presets" / "p.toml", kp=300.0, kd=30.0)
    sc = Scenario({"controller": {"name": "ctc-pid", "preset": "presets/p.toml", "gains": {"kd": 35.0}}}, tmp_path)
    assert sc.spec["controller"] == {"name": "ctc-pid", "gains": {"kp": 300.0, "kd": 35.0}}   # own gains win
    alone = Scenario({"controller": {"preset": "presets/p.toml"}}, tmp_path)                 # the preset's name
    assert alone.spec["controller"]["name"] == "ctc-pid"
    _, case, _ = sc.build(record=False)
    assert float(case.controller.params.kp[0]) == 300.0
    with pytest.raises(ScenarioError, match="holds gains of controller 'ctc-pid'"):
        Scenario({"controller": {"name": "dsmc", "preset": "presets/p.toml"}}, tmp_path)
    with pytest.raises(ScenarioError, match="not found"):
        Scenario({"controller": {"preset": "presets/missing.toml"}}, tmp_path)
    (tmp_path / "presets" / "bad.toml").write_text('controller = "ctc-pid"\ngain = {kp = 1.0}\n')
    with pytest.raises(ScenarioError, match="unknown key 'gain'"):
        Scenario({"controller": {"preset": "presets/bad.toml"}}, tmp_path)


def test_a_scenario_file_with_a_preset_runs_from_another_folder(tmp_path, monkeypatch):
    _preset(tmp_path / "p.toml", kp=300.0, kd=30.0)
    (tmp_path / "run.toml").write_text('duration = 0.2\ndt = 0.005\n[controller]\npreset = "p.toml"\n')
    monkeypatch.chdir(Path("/"))
    from dsmc_pin.scenarios import load_scenario

    assert load_scenario(tmp_path / "run.toml").spec["controller"]["gains"]["kp"] == 300.0


def test_a_campaign_changes_identity_and_keys_when_its_preset_changes(tmp_path):
    preset = _preset(tmp_path / "p.toml", kp=300.0)
    text = ('[base]\nscenario = "paper-fault-free"\nduration = 1.0\ndt = 0.005\n[base.controller]\n'
            'name = "ctc-pid"\npreset = "p.toml"\n[vary]\n"disturbance.scale" = [1.0, 2.0]\n')
    (tmp_path / "c.toml").write_text(text)
    first = load_campaign(tmp_path / "c.toml")
    assert "p.toml" in first.identity()["presets"]
    keys = [p.key for p in first.scenarios()]
    assert first.scenarios()[0].spec["controller"]["gains"] == {"kp": 300.0}
    _preset(preset, kp=310.0)
    second = load_campaign(tmp_path / "c.toml")
    assert second.identity_hash() != first.identity_hash()
    assert not set(keys) & {p.key for p in second.scenarios()}


def test_varying_a_preset_key_alone_is_refused():
    with pytest.raises(ScenarioError, match="vary whole controller tables"):
        Campaign("paper-fault-free", None, {"controller.preset": ["a.toml"]})


# ---------------------------------------------------------------------------- the command
def test_without_optuna_tune_exits_2_naming_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "optuna", None)
    (tmp_path / "c.toml").write_text(TINY)
    code = main(["tune", "ctc-pid", "--campaign", str(tmp_path / "c.toml"), "--trials", "1",
                 "--train-seeds", "0:2", "--holdout-seeds", "2:3"])
    err = capsys.readouterr().err
    assert code == 2 and 'dsmc-pin[tune]' in err and "Traceback" not in err


@pytest.mark.parametrize("train, hold, msg", [("0:2", "1:3", "overlap"), ("2:1", "3:4", "START < STOP"),
                                              ("0-2", "2:3", "START:STOP")])
def test_a_bad_split_exits_2(tmp_path, capsys, train, hold, msg):
    pytest.importorskip("optuna")
    (tmp_path / "c.toml").write_text(TINY)
    assert main(["tune", "ctc-pid", "--campaign", str(tmp_path / "c.toml"), "--trials", "1",
                 "--train-seeds", train, "--holdout-seeds", hold, "--out", str(tmp_path / "p.toml")]) == 2
    assert msg in capsys.readouterr().err


def test_on_a_paired_campaign_the_controller_is_one_of_its_values(tmp_path):
    camp = Campaign({"scenario": "paper-fault-free", "duration": 1.0, "dt": 0.005}, None,
                    {"controller": {"variants": {"pid": {"controller": {"name": "ctc-pid", "gains": {"ki": 0.0}}},
                                                 "pd": {"controller": {"name": "ctc-pd"}}}},
                     "disturbance.scale": [1.0, 2.0]}, pair=["controller"])
    chosen, name, fixed = _select(camp, "pid", {1})
    assert name == "ctc-pid" and fixed == {"ki": 0.0} and [p.sample for p in chosen] == [1]
    with pytest.raises(DsmcError, match=r"\['pd', 'pid'\]"):
        _select(camp, "ctc-pid", {0})


def _tune(tmp_path, *extra, trials="2", seed="0"):
    return ["tune", "ctc-pid", "--campaign", str(tmp_path / "c.toml"), "--trials", trials, "--train-seeds", "0:2",
            "--holdout-seeds", "2:3", "--out", str(tmp_path / "presets" / "pid.toml"), "--seed", seed, *extra]


@pytest.mark.slow
def test_tune_writes_a_preset_and_resumes_its_study(tmp_path, capsys):
    optuna = pytest.importorskip("optuna")
    (tmp_path / "c.toml").write_text(TINY)
    assert main(_tune(tmp_path)) == 0
    printed = capsys.readouterr().out
    assert "held out (1 scenarios)" in printed and "default gains" in printed
    preset = tmp_path / "presets" / "pid.toml"
    db = tmp_path / "presets" / "pid.db"
    assert preset.is_file() and db.is_file()
    study = optuna.load_study(study_name="ctc-pid-tiny-tune", storage=f"sqlite:///{db}")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 2 and done[0].user_attrs.get("defaults") is True        # the defaults first
    # the preset is a file scenarios name, and holds the best trial's gains
    sc = Scenario({"controller": {"preset": str(preset)}})
    best = study.best_trial.params
    assert {k: sc.spec["controller"]["gains"][k] for k in best} == pytest.approx(best)
    # the same command again: the budget is met, nothing more runs; a larger budget continues the study
    assert main(_tune(tmp_path)) == 0
    assert "nothing to run" in capsys.readouterr().out
    assert main(_tune(tmp_path, trials="3")) == 0
    assert len(optuna.load_study(study_name="ctc-pid-tiny-tune", storage=f"sqlite:///{db}").trials) == 3
    # another tuning in the same study is refused
    capsys.readouterr()
    assert main(_tune(tmp_path, "--tie-break", "error")) == 2
    assert "started for another tuning" in capsys.readouterr().err


@pytest.mark.slow
def test_two_processes_share_one_sqlite_study(tmp_path):
    optuna = pytest.importorskip("optuna")
    (tmp_path / "c.toml").write_text(TINY)
    cmd = [sys.executable, "-m", "dsmc_pin.cli"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs = [subprocess.Popen(cmd + _tune(tmp_path, trials="4", seed=str(seed)), cwd="/", env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for seed in (1, 2)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    study = optuna.load_study(study_name="ctc-pid-tiny-tune", storage=f"sqlite:///{tmp_path / 'presets' / 'pid.db'}")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    # the budget is shared: 4 finished trials (a process may finish one more while the other ends the budget)
    assert 4 <= len(done) <= 5, [t.state for t in study.trials]
    assert all("trial" in out for out in outs)          # both processes ran trials


def test_the_cmaes_sampler_is_optunas_and_needs_cmaes(monkeypatch):
    optuna = pytest.importorskip("optuna")
    pytest.importorskip("cmaes")
    from dsmc_pin.campaigns.tune import _sampler

    assert isinstance(_sampler(optuna, "cmaes", 3), optuna.samplers.CmaEsSampler)
    assert isinstance(_sampler(optuna, "tpe", 3), optuna.samplers.TPESampler)
    monkeypatch.setitem(sys.modules, "cmaes", None)
    with pytest.raises(DsmcError, match="needs the cmaes package"):
        _sampler(optuna, "cmaes", 3)


def test_the_built_in_baselines_declare_their_search_ranges_and_no_clamp_is_tuned():
    pid = {g.name: g for g in search_space("ctc-pid")}
    assert set(pid) == {"kp", "kd", "ki"} and all(g.declared for g in pid.values())   # i_max: tune=False
    adrc = {g.name for g in search_space("adrc")}
    assert "d_max" not in adrc and {"kp", "kd", "omega_o"} <= adrc
    printed = {g.name for g in search_space("paper-printed")}
    assert "k_hat0" not in printed and "d_hat0" not in printed       # initial conditions, not gains


@pytest.mark.slow
def test_gains_the_controller_refuses_together_score_nothing_and_the_study_goes_on(tmp_path, capsys, monkeypatch):
    optuna = pytest.importorskip("optuna")
    from dsmc_pin.campaigns import tune
    from dsmc_pin.campaigns.tune import GainRange

    # kp in [1, 2] with kd 46 and ki 1920: K_d K_p <= K_i, which the PID refuses (Routh-Hurwitz)
    monkeypatch.setattr(tune, "search_space", lambda name: [GainRange("kp", 1.0, 2.0, True, None, True)])
    (tmp_path / "c.toml").write_text(TINY)
    assert main(_tune(tmp_path)) == 2
    captured = capsys.readouterr()
    assert "gains refused" in captured.out and "Routh" in captured.out
    assert "every trial's gains were refused" in captured.err
    db = tmp_path / "presets" / "pid.db"
    study = optuna.load_study(study_name="ctc-pid-tiny-tune", storage=f"sqlite:///{db}")
    assert len(study.trials) == 2 and all(t.value == 0.0 and "refused" in t.user_attrs for t in study.trials)
