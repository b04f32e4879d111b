"""The signals the stages of the closed loop hand each other, one period at a time.

The loop's stages are joined by named signals (python-control's ``interconnect`` idea):
one array ``bus`` of shape (NSIG, B, n) whose rows are the per-joint signals of the
current control period of every scenario.  A stage reads the rows it needs and writes
the ones it produces, for its scenario row b only; nothing else passes between stages.

The first ten rows are the recorded signals, in the order the recorder stores them
(:data:`RECORDED`); the others are internal to a period.
"""

from __future__ import annotations

__all__ = ["Q", "V", "QM", "VM", "QD", "VD", "TAU", "USAT", "UAPP", "DIST", "AD", "LOCK", "KTRUE", "NSIG",
           "RECORDED", "N_RECORDED"]

#: True joint angles and rates at the period's start (rad, rad/s).
Q, V = 0, 1
#: What the sensors output and the controller sees (rad, rad/s).
QM, VM = 2, 3
#: The reference q_d, q̇_d (rad, rad/s) ...
QD, VD = 4, 5
#: ... the controller's command, after saturation and rate limit, and what the (possibly
#: faulty) actuator applies over the period's first plant step (N·m).
TAU, USAT, UAPP = 6, 7, 8
#: The external disturbance u_d at the period's start (N·m).
DIST = 9
#: q̈_d (rad/s²).
AD = 10
#: Reaction torque of locked joints over the first plant step (N·m; 0 where none).
LOCK = 11
#: The true fault gain K over the first plant step (1 where healthy), for the metrics.
KTRUE = 12
NSIG = 13

#: Names of the recorded signals (rows 0..9), as :class:`~dsmc_pin.results.SimulationResult` calls them.
RECORDED = ("q", "v", "q_meas", "v_meas", "q_ref", "v_ref", "tau_cmd", "tau_sat", "tau_applied", "disturbance")
N_RECORDED = len(RECORDED)
