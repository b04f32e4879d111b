"""The envelope's stiction term (issue 19, do no harm; docs/diagnosis.md, "Friction in
the baseline") widens rule 4's detection envelope only, not rule 7's quiet test: a lock
on a light joint, confirmed and probed, stays locked while its probe reads through the
lock.  On the Diagnoser directly: one joint, 12 N·m limit (probe A = 3 N·m), a baseline
not known (so the friction bound is the tolerance, c = 2 N·m), the joint still, its
reference moving, the residual reading the whole command as lost (r = −F[u]).  With the
term in the quiet test too (the first version) the probe's |e| <= 3 N·m is inside
0.12 |φ| + 1 + 2 N·m and the lock was cleared after clear_time."""

from __future__ import annotations

import numpy as np

from dsmc_pin.diagnosis import LOCKED, Diagnoser, DiagnosisParams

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
