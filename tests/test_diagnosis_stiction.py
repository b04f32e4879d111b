"""The envelope's stiction term (issue 19, do no harm; docs/diagnosis.md, "Friction in
the baseline") widens rule 4's detection envelope only, not rule 7's quiet test: a lock
on a light joint, confirmed and probed, stays locked while its probe reads through the
lock.  On the Diagnoser directly: one joint, 12 N·m limit (probe A = 3 N·m), a baseline
not known (so the friction bound is the tolerance, c = 2 N·m), the joint still, its
reference moving, the residual reading the whole command as lost (r = −F[u]).  With the
term in the quiet test too (the first version) the probe's |e| <= 3 N·m is inside
0.12 |φ| + 1 + 2 N·m and the lock was cleared after clear_time.

The term's price, on the same joint: a lock at rest under a held command is detected
above the stiction allowance and not below it (the second test is the documented
limitation, an expected failure that flips when it is lifted)."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin.diagnosis import DETECTED, LOCKED, Diagnoser, DiagnosisParams

T = 1e-3


def test_a_probed_lock_at_rest_on_a_light_joint_is_not_cleared():
    d = Diagnoser(DiagnosisParams(), n=1, B=1, period=T, u_max=np.array([12.0]))
    assert d.probe_amplitude[0, 0] == 3.0
    s = d.initial_state()
    one = np.ones((1, 1), dtype=bool)
    s = s._replace(k=5000, alarm=one, code=np.full((1, 1), LOCKED), confirmed=one.copy(),
                   detected_at=np.full((1, 1), 4.0), classified_at=np.full((1, 1), 4.1))
    t0, peak = 5.0, 0.0
    for i in range(int(1.5 / T)):
        t = t0 + i * T
        u = d.probe(s, t)
        s, code = d.step(s, t, u, np.zeros((1, 1)), {"residual": -s.phi.copy()}, v_ref=np.full((1, 1), 0.5))
        assert code[0, 0] == LOCKED and s.alarm[0, 0], (t, code)
        peak = max(peak, float(np.abs(s.phi).max()))
    assert peak > 1.8          # the probe excites the quiet test (|φ| >= 0.6 A)


def _lock_at_rest(U: float, duration: float = 1.0):
    """A joint locked at rest from t0 = 5 s under a held command U (N·m), asked to move
    (v_ref = 0.5 rad/s), the residual reading the whole command as lost, baseline not
    known: (the delay to the alarm or None, the first class or None)."""
    d = Diagnoser(DiagnosisParams(), n=1, B=1, period=T, u_max=np.array([12.0]))
    s = d.initial_state()._replace(k=5000)
    alarm_after, first = None, None
    for i in range(int(duration / T)):
        t = 5.0 + i * T
        s, code = d.step(s, t, np.full((1, 1), U), np.zeros((1, 1)), {"residual": -s.phi.copy()},
                         v_ref=np.full((1, 1), 0.5))
        if alarm_after is None and s.alarm[0, 0]:
            alarm_after = i * T
        if first is None and code[0, 0] not in (0, DETECTED):
            first = int(code[0, 0])
    return alarm_after, first


@pytest.mark.parametrize("U", [4.0, 6.0, 10.0])
def test_a_lock_at_rest_under_a_command_above_the_stiction_allowance_is_detected(U):
    """The price of the stiction term is bounded: where the fit is not used the detection
    envelope at rest is α |φ| + r₀ + c = 0.12 U + 1 + 2 N·m, so a lock at rest under a
    command above (r₀ + c) / (1 − α) = 3.4 N·m (measured edge, with the CUSUM's drift:
    3.47–3.49 N·m) is still detected and classified locked
    (measured: 17, 8 and 5 ms to the alarm at 4, 6 and 10 N·m; locked 66, 57, 54 ms
    after the lock)."""
    alarm_after, first = _lock_at_rest(U)
    assert alarm_after is not None and alarm_after <= 0.05, alarm_after
    assert first == LOCKED, first


@pytest.mark.xfail(strict=True, reason="the stiction term's stated price (docs/diagnosis.md): where the friction "
                   "fit is not used, a lock at rest under a command below (r0 + c) / (1 - alpha) = 3.4 N·m reads "
                   "like stiction and raises no alarm")
def test_a_lock_at_rest_under_a_small_command_is_detected():
    alarm_after, _ = _lock_at_rest(3.0)
    assert alarm_after is not None
