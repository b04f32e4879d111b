"""Rule 8's early give-back (issue 19, "undo a reconfiguration when the evidence goes
away"), on :meth:`Diagnoser._classify` directly: a confirmed free-swinging or stuck joint
whose window holds one probe period already and says with confidence that the probe is
delivered (κ − 2 se(κ) ≥ k_back) is given back then; a window that says it is not
delivered keeps it, and so does a shorter one; a lock is judged by its stillness only;
with probe_period ≥ review_window the early look is off.  Windows built from a probe
sinusoid and the delivered torque κ φ (c = 1, the filters long settled)."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin.diagnosis import FREE, LOCKED, PARTIAL, STUCK, Diagnoser, DiagnosisParams

T = 1e-3


def _window(d: Diagnoser, periods: int, kappa: float, v_rms: float = 0.5):
    """The window sums (1, 2, 9) of joint 2 after ``periods`` periods of the probe
    A sin(2π t / probe_period) delivered with gain κ (joint 1: nothing)."""
    t = np.arange(periods) * T
    ph = d.probe_amplitude[0, 1] * np.sin(2.0 * np.pi * t / d.params.probe_period)
    yh = kappa * ph + 0.01 * np.sin(2.0 * np.pi * 37.0 * t)          # a little unexplained torque
    v2 = np.full(periods, v_rms ** 2)
    obs = np.stack([np.ones(periods), np.ones(periods), ph, ph * ph, yh, ph * yh, yh * yh, v2, v2 * 100.0], axis=-1)
    sums = np.zeros((1, 2, 9))
    sums[0, 1] = obs.sum(axis=0)
    return sums


def _classify(d: Diagnoser, sums, code_j2: int, confirmed: bool = True):
    code = np.array([[0, code_j2]])
    return d._classify(sums, code, np.array([[False, True]]), np.array([[np.nan, 3.0]]),
                       fit=np.full((1, 2, 2), np.nan), k0=np.ones((1, 2)), k_var=None, t=5.0,
                       w_hold=np.zeros((1, 2)), confirmed=np.array([[False, confirmed]]),
                       alive=np.ones((1, 2), dtype=bool))


def _diagnoser(**kw) -> Diagnoser:
    return Diagnoser(DiagnosisParams(**kw), n=2, B=1, period=T, u_max=np.array([100.0, 100.0]))


@pytest.mark.parametrize("lost", [FREE, STUCK])
def test_a_delivered_probe_gives_the_joint_back_after_one_probe_period(lost):
    d = _diagnoser()
    code, _, _, confirmed, restart = _classify(d, _window(d, d.early_n, kappa=1.0), lost)
    assert code[0, 1] == PARTIAL and not confirmed[0, 1] and restart[0, 1]


def test_not_before_one_probe_period():
    d = _diagnoser()
    code, _, _, confirmed, restart = _classify(d, _window(d, d.early_n - 1, kappa=1.0), FREE)
    assert code[0, 1] == FREE and confirmed[0, 1] and not restart[0, 1]


def test_a_probe_not_delivered_keeps_the_joint_passive():
    d = _diagnoser()
    code, _, _, confirmed, restart = _classify(d, _window(d, d.early_n, kappa=0.0), FREE)
    assert code[0, 1] == FREE and confirmed[0, 1] and not restart[0, 1]


def test_a_lock_is_not_given_back_early():
    d = _diagnoser()
    code, _, _, confirmed, _ = _classify(d, _window(d, d.early_n, kappa=1.0, v_rms=0.0), LOCKED)
    assert code[0, 1] == LOCKED and confirmed[0, 1]


def test_an_unconfirmed_class_is_not_given_back_early():
    d = _diagnoser()
    code, _, _, confirmed, _ = _classify(d, _window(d, d.early_n, kappa=1.0), FREE, confirmed=False)
    assert code[0, 1] == FREE and not confirmed[0, 1]


def test_off_when_the_probe_period_reaches_the_review_window():
    d = _diagnoser(probe_period=0.6)
    assert d.early_n == d.review_n
    code, _, _, confirmed, _ = _classify(d, _window(d, d.review_n - 1, kappa=1.0), FREE)
    assert code[0, 1] == FREE and confirmed[0, 1]
