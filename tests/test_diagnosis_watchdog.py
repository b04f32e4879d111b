"""Rule 10 of the diagnosis (issue 19, "verify every reconfiguration"): while a lost class
is acted on, the joints still controlled are watched; a tracking error that stays beyond
the bound reverts the scenario's reconfiguration (the lost joint is given back as a
partial loss) and vetoes acting on lost classes for a while.  On the Diagnoser's state
directly: a scenario with joint2 confirmed free-swinging."""

from __future__ import annotations

import numpy as np

from dsmc_pin.diagnosis import FREE, PARTIAL, Diagnoser, DiagnosisParams

T = 0.005


def _acting(params: DiagnosisParams):
    d = Diagnoser(params, n=2, B=1, period=T)
    s = d.initial_state()
    code = s.code.copy()
    code[0, 1] = FREE
    return d, s._replace(k=500, alarm=np.array([[False, True]]), code=code, confirmed=np.array([[False, True]]),
                         e_peak=np.array([[0.01, 0.01]]), detected_at=np.array([[np.nan, 4.0]]))


def _run(d, s, periods, e1, residual0=0.0):
    diag = {"residual": np.array([[residual0, 0.0]])}
    for k in range(periods):
        s, _ = d.step(s, 5.0 + k * T, np.zeros((1, 2)), np.zeros((1, 2)), diag, e_track=np.array([[e1, 0.0]]))
    return s


def test_an_error_within_the_bound_keeps_the_reconfiguration():
    p = DiagnosisParams(watch_time=0.05)
    d, s = _acting(p)
    bound = max(p.watch_factor * 0.01, 0.01 + p.watch_floor)          # 0.11 rad
    s = _run(d, s, 20, 0.9 * bound)
    assert d.actionable(s)[0, 1] == FREE and s.veto[0, 0] == 0


def test_an_error_beyond_the_bound_for_watch_time_reverts_and_vetoes():
    p = DiagnosisParams(watch_time=0.05)
    d, s = _acting(p)
    s1 = _run(d, s, 9, 0.2)                        # 9 periods beyond: not yet (watch_time = 10 periods)
    assert d.actionable(s1)[0, 1] == FREE
    s2 = _run(d, s, 10, 0.2)
    assert s2.code[0, 1] == PARTIAL and d.actionable(s2)[0, 1] == PARTIAL
    assert s2.veto[0, 0] > 0.9 * p.watch_veto / T


def test_a_new_alarm_on_a_controlled_joint_alone_does_not_revert():
    """A coupled joint's alarm right after a reconfiguration is no reason to revert (a true
    lock's coupled joint alarmed 24 ms after acting in the ablation's sample 99; reverting
    there failed the sample): only the tracking error's persistence counts."""
    p = DiagnosisParams()
    d, s = _acting(p)
    s = s._replace(g=np.array([[p.cusum_threshold - 0.1, 0.0]]))      # joint1's test about to cross
    s = _run(d, s, 1, 0.0, residual0=50.0)
    assert s.alarm[0, 0] and d.actionable(s)[0, 1] == FREE and s.veto[0, 0] == 0


def test_without_a_tracking_error_there_is_no_watchdog():
    d, s = _acting(DiagnosisParams(watch_time=0.05))
    diag = {"residual": np.zeros((1, 2))}
    for k in range(20):
        s, _ = d.step(s, 5.0 + k * T, np.zeros((1, 2)), np.zeros((1, 2)), diag)
    assert d.actionable(s)[0, 1] == FREE
