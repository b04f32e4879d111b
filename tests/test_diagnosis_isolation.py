"""Rule 11 of the diagnosis (issue 19, "passive only while sure"): the isolation separates
at most ``max_alarmed`` faulty joints of a scenario at once; with more alarmed joints the
evidence does not isolate, so a reconfiguration is reverted (the lost joint given back as
a partial loss) and no lost class is acted on while they stand.  On the Diagnoser's state
directly: a four-joint scenario with joint 4 confirmed free-swinging, and a second
scenario beside it that must not be touched."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin.diagnosis import DETECTED, FREE, PARTIAL, Diagnoser, DiagnosisParams
from dsmc_pin.errors import ParameterError

T = 0.005
N = 4


def _state(params: DiagnosisParams, alarmed: list[int]):
    """Scenario 0: joint 4 free-swinging and acted on, and ``alarmed`` (other joints)
    alarmed with no class yet; scenario 1: the same lost joint alone."""
    d = Diagnoser(params, n=N, B=2, period=T)
    s = d.initial_state()
    code, alarm, confirmed = s.code.copy(), np.zeros((2, N), bool), np.zeros((2, N), bool)
    code[:, 3], alarm[:, 3], confirmed[:, 3] = FREE, True, True
    for j in alarmed:
        code[0, j], alarm[0, j] = DETECTED, True
    det = np.where(alarm, 4.0, np.nan)
    return d, s._replace(k=1000, alarm=alarm, code=code, confirmed=confirmed, detected_at=det)


def _step(d, s):
    diag = {"residual": np.zeros((2, N))}
    s, _ = d.step(s, 5.0, np.zeros((2, N)), np.zeros((2, N)), diag)
    return s


def test_a_lost_joint_and_one_more_alarm_keep_the_reconfiguration():
    d, s = _state(DiagnosisParams(), alarmed=[0])
    s = _step(d, s)
    assert d.actionable(s)[0, 3] == FREE and d.actionable(s)[1, 3] == FREE and s.veto[0, 0] == 0


def test_more_alarmed_joints_than_the_isolation_separates_revert_and_veto():
    p = DiagnosisParams()
    d, s = _state(p, alarmed=[0, 1])
    s = _step(d, s)
    acted = d.actionable(s)
    assert acted[0, 3] == PARTIAL and s.code[0, 3] == PARTIAL
    assert s.veto[0, 0] > 0.9 * p.watch_veto / T
    assert acted[1, 3] == FREE and s.veto[1, 0] == 0          # the other scenario is not touched


def test_max_alarmed_is_a_parameter():
    d, s = _state(DiagnosisParams(max_alarmed=3), alarmed=[0, 1])
    s = _step(d, s)
    assert d.actionable(s)[0, 3] == FREE


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "2"])
def test_max_alarmed_must_be_a_whole_number_of_joints(bad):
    with pytest.raises(ParameterError, match="max_alarmed"):
        DiagnosisParams(max_alarmed=bad)
