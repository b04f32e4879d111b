"""The divergence watch: the one place a scenario is judged to have diverged, and why.

Every period, for each scenario, the loop checks what each stage produced, in the order
they produced it, and the state after the plant's steps; the first rule that applies
retires the scenario at that period with its reason (:data:`REASONS`), and the others
carry on.  A stage that produced non-finite values is named before the state it would
then corrupt; its period is not recorded and its sample does not enter the metrics
(results never hold NaN).  A state that left its bounds after the step: the period's
sample (taken before the step) is still valid and counts.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .jit import kernel

__all__ = ["REASONS", "WatchArgs", "finite_row", "state_code", "reason"]

#: code -> (reason, whether the period's step had been taken: the state after it is bad).
REASONS = {1: ("sensor stage produced non-finite values", False),
           2: ("controller produced a non-finite torque", False),
           8: ("controller produced non-finite diagnostics", False),
           3: ("actuator or fault stage produced a non-finite torque", False),
           7: ("disturbance stage produced non-finite values", False),
           4: ("non-finite state", True),
           5: ("|q| exceeded q_max = {q_max:g} rad", True),
           6: ("|dq| exceeded v_max = {v_max:g} rad/s", True)}


class WatchArgs(NamedTuple):
    """The watch's bounds, and per scenario whether it is still running and, once
    retired, the period and code of its retirement."""

    q_max: float
    v_max: float
    bounded: np.ndarray       # (n,) bool: joints whose |q| is bounded (not a continuous joint)
    live: np.ndarray          # (B,) bool
    code: np.ndarray          # (B,) int64 (0 while live)
    period: np.ndarray        # (B,) int64 the period it was retired at


@kernel
def finite_row(x):
    """Whether every entry of the 1-D array x is finite."""
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return False
    return True


@kernel
def state_code(W, Q, V, n):
    """4, 5 or 6 (:data:`REASONS`) for a state row (Q (nq,), V (nv,)) that is not finite
    or out of bounds (the joints are the last n entries; a continuous joint's angle has
    no bound), 0 if it is fine."""
    if not (finite_row(Q) and finite_row(V)):
        return 4
    nq, nv = Q.shape[0], V.shape[0]
    for j in range(n):
        if W.bounded[j] and abs(Q[nq - n + j]) > W.q_max:
            return 5
    for j in range(n):
        if abs(V[nv - n + j]) > W.v_max:
            return 6
    return 0


def reason(code: int, q_max: float, v_max: float) -> tuple[str, bool]:
    """(the reason of ``code``, whether the step had been taken)."""
    text, after = REASONS[int(code)]
    return text.format(q_max=q_max, v_max=v_max), after
