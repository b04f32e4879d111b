"""The strict success rule (dsmc_pin/verdict.py) and the recovery dwell (issue 22 item 21).

Every input is made by hand (a metrics dict, or samples fed to MetricsAccumulator.update_block)
so that the answer is known without running a simulation."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin.errors import ParameterError
from dsmc_pin.faults import DriftFault, IntermittentFault, LockedJoint, LossOfEffectiveness, StuckActuator
from dsmc_pin.metrics import MetricsAccumulator, MetricsConfig
from dsmc_pin.verdict import judge, judge_row, judge_scenario

NAMES = ["joint1", "joint2"]


def _m(final, *, tv=(100.0, 50.0), lost=None, diverged=False, final_from=9.0):
    out = {"final_max_error": final, "torque_total_variation": list(tv), "diverged": diverged,
           "final_from": final_from}
    if lost is not None:
        out["lost_joints"] = lost
    return out


def _judge(metrics, faults=(), duration=10.0, **kw):
    return judge(metrics, list(faults), NAMES, duration=duration, **kw)


# ---------------------------------------------------------------------------- the rule
def test_healthy_run_within_the_bound_succeeds_and_reports_its_numbers():
    v = _judge(_m([0.004, 0.009]))
    assert v.success and v.reason == "" and not v.diverged
    assert v.worst_final_error == 0.009 and v.torque_tv == 150.0
    assert v.excluded == () and v.healthy_abandoned == ()


def test_one_joint_over_the_bound_fails_and_names_it():
    v = _judge(_m([0.004, 0.0101]))
    assert not v.success and "joint2" in v.reason and "joint1" not in v.reason
    assert v.worst_final_error == 0.0101


def test_the_threshold_is_a_parameter():
    assert _judge(_m([0.004, 0.02]), threshold=0.05).success
    assert not _judge(_m([0.004, 0.02]), threshold=0.01).success


@pytest.mark.parametrize("fault", [
    LossOfEffectiveness(1, 5.0, factor=0.0),                        # free swing
    StuckActuator(1, 5.0, torque=3.0),
    LockedJoint(1, 5.0),
    DriftFault(1, 5.0, rate=0.5, floor=0.0),                        # k = 0 from 7 s, before the window (9 s)
    IntermittentFault(1, 5.0, factor=0.0, duty=1.0),                # acting all the time
    LossOfEffectiveness(1, 9.0, factor=0.0),                        # onset exactly at the window's start
    LossOfEffectiveness(1, 5.0, factor=0.0, end=10.0),              # ends with the run
])
def test_a_joint_made_uncontrollable_by_its_fault_is_excluded(fault):
    v = _judge(_m([0.004, 2.5]), [fault])
    assert v.success, v.reason
    assert v.excluded == ("joint2",) and v.worst_final_error == 0.004


@pytest.mark.parametrize("fault", [
    LossOfEffectiveness(1, 5.0, factor=0.3),                        # partial: still controllable
    LossOfEffectiveness(1, 9.5, factor=0.0),                        # onset inside the window
    LossOfEffectiveness(1, 5.0, factor=0.0, end=8.0),               # over before the window
    LossOfEffectiveness(1, 5.0, factor=0.0, end=9.5),               # over before the run's end
    DriftFault(1, 5.0, rate=0.5, floor=0.2),                        # never reaches 0
    DriftFault(1, 5.0, rate=0.2, floor=0.0),                        # reaches 0 at 10 s, after the window starts
    IntermittentFault(1, 5.0, factor=0.0, duty=0.5),                # comes and goes
    StuckActuator(0, 5.0),                                          # another joint's fault
])
def test_any_other_fault_leaves_its_joint_judged(fault):
    v = _judge(_m([0.004, 2.5]), [fault])
    assert not v.success and "joint2" in v.reason
    assert "joint2" not in v.excluded


def test_the_exclusion_is_decided_by_the_faults_alone_not_by_the_diagnosis():
    free_swing = [LossOfEffectiveness(1, 5.0, factor=0.0)]
    # a baseline that kept commanding the free joint and one that abandoned it: the same verdict
    assert _judge(_m([0.004, 2.5]), free_swing) == _judge(_m([0.004, 2.5], lost=["joint2"]), free_swing)


def test_a_healthy_joint_abandoned_is_a_failure_however_small_the_errors():
    v = _judge(_m([0.001, 0.001], lost=["joint1"]))
    assert not v.success and v.healthy_abandoned == ("joint1",) and "abandoned" in v.reason
    # a partially faulted joint is still controllable: abandoning it is abandoning a healthy joint
    v = _judge(_m([0.001, 0.001], lost=["joint2"]), [LossOfEffectiveness(1, 5.0, factor=0.5)])
    assert not v.success and v.healthy_abandoned == ("joint2",)
    # the free-swinging joint may be let go
    v = _judge(_m([0.001, 3.0], lost=["joint2"]), [LossOfEffectiveness(1, 5.0, factor=0.0)])
    assert v.success and v.healthy_abandoned == ()


def test_abandoned_means_left_passive_by_the_accommodation_not_only_classified():
    """A class the diagnosis did not confirm (or an accommodation that is off) leaves the
    joint commanded: ``passive_joints`` (what the controller was given) decides, and
    ``lost_joints`` only for results that predate it."""
    classified_only = dict(_m([0.001, 0.001], lost=["joint1"]), passive_joints=[])
    assert _judge(classified_only).success and _judge(classified_only).healthy_abandoned == ()
    made_passive = dict(_m([0.001, 0.001], lost=["joint1"]), passive_joints=["joint1"])
    assert not _judge(made_passive).success and _judge(made_passive).healthy_abandoned == ("joint1",)
    assert not _judge(_m([0.001, 0.001], lost=["joint1"])).success      # no passive_joints: the classes


def test_diverged_missing_window_and_nothing_to_judge_fail():
    assert _judge(_m([0.001, 0.001], diverged=True)).reason == "diverged"
    v = _judge(_m(None))
    assert not v.success and v.worst_final_error is None and "final window" in v.reason
    both = [LockedJoint(0, 5.0), LockedJoint(1, 5.0)]
    v = _judge(_m([0.0, 0.0]), both)
    assert not v.success and "no joint left" in v.reason and v.excluded == ("joint1", "joint2")
    assert not _judge(_m([0.001, float("nan")])).success


def test_the_window_start_comes_from_the_metrics_else_from_duration_and_window():
    loss = [LossOfEffectiveness(1, 8.5, factor=0.0)]
    # metrics measured from 8 s: the 8.5 s onset is inside the window, joint2 is judged
    assert not _judge(_m([0.001, 1.0], final_from=8.0), loss).success
    # no final_from: duration − final_window = 9 s, the onset is before it
    metrics = _m([0.001, 1.0])
    del metrics["final_from"]
    assert _judge(metrics, loss).success
    assert not _judge(metrics, loss, final_window=2.0).success


def test_torque_tv_is_the_sum_over_joints_or_none():
    assert _judge(_m([0.0, 0.0], tv=(1.5, 2.25))).torque_tv == 3.75
    assert _judge(_m([0.0, 0.0], tv=(1.5, float("nan")))).torque_tv is None


def test_judge_scenario_resolves_joint_names_and_uses_the_scenarios_metrics_settings():
    from dsmc_pin.scenarios import Scenario

    spec = {"duration": 4.0, "dt": 0.002, "faults": [{"type": "loss", "joint": "joint2", "onset": 1.0,
                                                      "factor": 0.0}], "metrics": {"threshold": 0.05}}
    sc = Scenario(spec)
    v = judge_scenario(sc, _m([0.04, 3.0], final_from=3.0))
    assert v.success and v.excluded == ("joint2",)          # 0.04 <= the scenario's 0.05
    assert not judge_row({"outcome": "error", "metrics": None}, sc).success
    assert judge_row({"outcome": "diverged", "metrics": _m([0.0, 0.0], final_from=3.0)}, sc).reason == "diverged"


# ---------------------------------------------------------------------------- the dwell (issue 22 item 21)
T = 0.01
DEFAULT = MetricsConfig()


def _run(err: np.ndarray, faults, cfg=DEFAULT, k_hat=None, k_true=None, end=None):
    """Feed per-sample errors (K,) of one scenario with one joint at period T from t = 0."""
    K = err.shape[0]
    t = np.arange(K) * T
    E = err.reshape(K, 1, 1)
    tau = np.zeros((K, 1, 1))
    acc = MetricsAccumulator(1, 1, [faults], T, cfg, end=end)
    acc.update_block(t, E, tau, None, None if k_hat is None else k_hat.reshape(K, 1, 1),
                     tau_applied=tau, k_true=None if k_true is None else k_true.reshape(K, 1, 1))
    return acc.finish(0, K * T)


def _error(tail: float, before: float = 0.001, during: float = 0.5, K: int = 1000, onset: float = 1.0):
    """Error ``before`` until onset, ``during`` after it, then ``before`` again for the last ``tail`` s."""
    t = np.arange(K) * T
    e = np.where(t < onset - 1e-9, before, during)
    e[t >= K * T - tail - 1e-9] = before
    return e


def test_a_final_dip_shorter_than_the_dwell_is_no_recovery():
    f = _run(_error(0.05), [LockedJoint(0, 1.0)])["faults"][0]
    assert f["recovery_time"] is None                 # was 8.95 s: the last 50 ms below the band
    assert f["recovery_time_relative"] is None


def test_a_stay_of_at_least_the_dwell_to_the_end_is_a_recovery():
    f = _run(_error(0.6), [LockedJoint(0, 1.0)])["faults"][0]
    assert f["recovery_time"] == pytest.approx(9.4 - 1.0)      # back in the band at 9.40 s, for 0.6 s
    assert f["recovery_time_relative"] == pytest.approx(8.4)
    f = _run(_error(0.5), [LockedJoint(0, 1.0)])["faults"][0]   # exactly the dwell
    assert f["recovery_time"] == pytest.approx(8.5)
    f = _run(_error(0.49), [LockedJoint(0, 1.0)])["faults"][0]  # one sample short of it
    assert f["recovery_time"] is None


def test_the_dwell_is_a_setting_and_never_leaving_is_zero():
    f = _run(_error(0.05), [LockedJoint(0, 1.0)], MetricsConfig(dwell=0.04))["faults"][0]
    assert f["recovery_time"] == pytest.approx(8.95)
    f = _run(np.full(1000, 0.001), [LockedJoint(0, 1.0)])["faults"][0]
    assert f["recovery_time"] == 0.0 and f["recovery_time_relative"] == 0.0


def test_the_dwell_ends_at_the_faults_window_not_the_run():
    # second fault at 6 s: the first fault's window is [1, 6); back in the band from 5.3 s
    t = np.arange(1000) * T
    e = np.where((t >= 1.0 - 1e-9) & (t < 5.3 - 1e-9), 0.5, 0.001)
    e[t >= 6.0 - 1e-9] = 0.5
    faults = [LossOfEffectiveness(0, 1.0, factor=0.5), LossOfEffectiveness(0, 6.0, factor=0.4)]
    first, second = _run(e, faults)["faults"]
    assert first["recovery_time"] == pytest.approx(4.3) and second["recovery_time"] is None


def test_k_hat_settling_needs_the_dwell_too():
    K = 1000
    t = np.arange(K) * T
    k_true = np.where(t >= 1.0 - 1e-9, 0.5, 1.0)
    err = np.full(K, 0.001)
    fault = [LossOfEffectiveness(0, 1.0, factor=0.5)]
    late = np.where(t >= 9.95 - 1e-9, 0.5, 1.0)                 # k̂ reaches k only for the last 50 ms
    assert _run(err, fault, k_hat=late, k_true=k_true)["faults"][0]["k_hat_settle_time"] is None
    early = np.where(t >= 3.0 - 1e-9, 0.5, 1.0)                 # from 3 s on
    assert _run(err, fault, k_hat=early, k_true=k_true)["faults"][0]["k_hat_settle_time"] == pytest.approx(2.0)


def test_the_final_window_follows_the_config_when_the_run_end_is_given():
    t = np.arange(1000) * T
    e = np.where((t >= 8.0 - 1e-9) & (t < 8.5 - 1e-9), 0.3, 0.001)
    one = _run(e, [], end=10.0)
    two = _run(e, [], MetricsConfig(final_window=2.0), end=10.0)
    assert one["final_from"] == 9.0 and one["final_max_error"] == [0.001]
    assert two["final_from"] == 8.0 and two["final_max_error"] == [0.3]


def test_bad_settings_are_refused_with_their_name():
    with pytest.raises(ParameterError, match="metrics.dwell"):
        MetricsConfig(dwell=-1.0)
    with pytest.raises(ParameterError, match="metrics.final_window"):
        MetricsConfig(final_window=0.0)
