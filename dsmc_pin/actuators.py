"""The actuator stage: from the controller's command to the torque a healthy drive delivers.

Order (the faults and the disturbance come after this stage, in the simulator)::

    command u  ->  saturation  ->  rate limit  ->  first-order lag  ->  fault  ->  + u_d  ->  plant
                   |u| <= u_max     |Δu| <= r T     ẏ = ω (u − y)

* saturation: per joint at ``limit`` N·m (the URDF's effort limits with
  ``limit="urdf"``), applied once per control period to the held command;
* rate limit: the saturated command may change by at most ``rate_limit · T`` N·m per
  control period T (N·m/s);
* lag: a first-order actuator of bandwidth ω (rad/s), advanced exactly over each plant
  step dt with the command held: y ← y + (1 − e^{−ω dt})(u − y).  The torque held over
  a plant step is y at the start of that step, so the step response at plant step j
  is y_j = u (1 − e^{−ω j dt}).  A joint without a lag holds u itself, also in a batch
  where other joints or scenarios have one.

Each call of the stage is one compiled kernel on (B, n) arrays, elementwise
(:func:`actuator_command` once per period, :func:`actuator_deliver` once per plant
step): the one implementation of these rules.

The controller knows its own command and the limits (a controller with a ``u_max``
parameter is told them), never the fault.  Results record the commanded torque
(``tau_cmd``), the torque after saturation and rate limit (``tau_sat``) and the torque
the (possibly faulty) actuator applies (``tau_applied``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .errors import DimensionError, ParameterError
from .jit import kernel
from .signals import as_joint_array

__all__ = ["Actuators", "ActuatorBank", "ActuatorState", "actuator_command", "actuator_deliver"]


def _positive_or_none(name: str, value):
    if value is None:
        return None
    flags = [value] if not isinstance(value, (list, tuple)) else list(value)
    if any(isinstance(x, (bool, np.bool_)) for x in flags):
        raise ParameterError(f"actuators.{name} must be a number in its unit (or one per joint), got {value!r}")
    arr = as_joint_array(f"actuators.{name}", value)
    if not np.all(arr > 0):
        raise ParameterError(f"actuators.{name} must be > 0 (or omitted for none), got {np.asarray(value).tolist()!r}")
    return arr


@dataclass(frozen=True)
class Actuators:
    """A per-joint actuator model (see the module doc); scalars apply to every joint.

    limit : saturation torque, N·m (> 0; inf or None: none), or ``"urdf"`` for the
        plant URDF's effort limits.
    rate_limit : largest rate of the saturated command, N·m/s (> 0; None: none).
    bandwidth : first-order lag bandwidth ω, rad/s (> 0; None: no lag).
    """

    limit: float | Sequence[float] | np.ndarray | str | None = None
    rate_limit: float | Sequence[float] | np.ndarray | None = None
    bandwidth: float | Sequence[float] | np.ndarray | None = None

    def __post_init__(self):
        if isinstance(self.limit, str):
            if self.limit != "urdf":
                raise ParameterError(f"actuators.limit must be torques in N·m or 'urdf', got {self.limit!r}")
        else:
            object.__setattr__(self, "limit", _positive_or_none("limit", self.limit))
        object.__setattr__(self, "rate_limit", _positive_or_none("rate_limit", self.rate_limit))
        object.__setattr__(self, "bandwidth", _positive_or_none("bandwidth", self.bandwidth))
        if self.bandwidth is not None and not np.all(np.isfinite(self.bandwidth)):
            raise ParameterError(f"actuators.bandwidth must be finite (omit it for no lag), got {self.bandwidth!r}")

    def resolve(self, effort_limits: np.ndarray) -> Actuators:
        """A copy with ``limit="urdf"`` replaced by the given effort limits (N·m)."""
        if isinstance(self.limit, str):
            lim = np.asarray(effort_limits, dtype=float)
            if not np.all(lim > 0):
                raise ParameterError(f"actuators.limit = 'urdf' needs effort limits > 0 in the URDF, "
                                     f"got {lim.tolist()}")
            return Actuators(lim, self.rate_limit, self.bandwidth)
        return self

    @property
    def ideal(self) -> bool:
        lim = self.limit
        return bool((lim is None or (not isinstance(lim, str) and np.all(np.isinf(lim))))
                    and self.rate_limit is None and self.bandwidth is None)

    def to_dict(self) -> dict:
        def conv(x):
            return x if x is None or isinstance(x, str) else np.asarray(x).tolist()

        return {"limit": conv(self.limit), "rate_limit": conv(self.rate_limit), "bandwidth": conv(self.bandwidth)}


class ActuatorState(NamedTuple):
    """The stage's memory (never modified once returned: each call makes a new state)."""

    u_sat: np.ndarray         # (B, n) last saturated, rate-limited command, N·m
    y: np.ndarray             # (B, n) lag output, N·m


# ---------------------------------------------------------------------------- the kernels
@kernel
def actuator_command(u, u_prev, limit, max_step):
    """Once per control period, on (B, n) arrays: the command u (N·m) saturated at ±limit,
    then rate-limited to |u_sat − u_prev| <= max_step (N·m per period; inf: none).

    A NaN command stays NaN (the loop retires the scenario), as with numpy's clip.
    """
    B, n = u.shape
    out = np.empty((B, n))
    for b in range(B):
        for i in range(n):
            x = u[b, i]
            lim = limit[b, i]
            if x > lim:
                x = lim
            elif x < -lim:
                x = -lim
            r = max_step[b, i]
            if r < np.inf:
                d = x - u_prev[b, i]
                if d > r:
                    d = r
                elif d < -r:
                    d = -r
                x = u_prev[b, i] + d
            out[b, i] = x
    return out


@kernel
def actuator_deliver(u_sat, y, beta, lagged):
    """Once per plant step, on (B, n) arrays: the torque held over this step and the lag's
    next output.  A lagged joint (``lagged[b, i]``) holds y and advances
    y <- y + β (u_sat − y), β = 1 − e^{−ω dt}; any other joint holds u_sat.

    Returns ``(held, y_next)``.
    """
    B, n = u_sat.shape
    held = np.empty((B, n))
    y_next = np.empty((B, n))
    for b in range(B):
        for i in range(n):
            if lagged[b, i]:
                held[b, i] = y[b, i]
                y_next[b, i] = y[b, i] + beta[b, i] * (u_sat[b, i] - y[b, i])
            else:
                held[b, i] = u_sat[b, i]
                y_next[b, i] = u_sat[b, i]
    return held, y_next


class ActuatorBank:
    """The (resolved) actuator models of B scenarios on (B, n) arrays.

    Each call is one compiled kernel (:func:`actuator_command`, :func:`actuator_deliver`),
    elementwise, so a scenario gives the same torques alone and in any batch.
    """

    def __init__(self, models: Sequence[Actuators | None], n: int, period: float, dt: float):
        self.B, self.n = len(models), n
        ms = [m if m is not None else Actuators() for m in models]
        for m in ms:
            if isinstance(m.limit, str):
                raise ParameterError("actuator limits 'urdf' must be resolved against the plant first")
            for k in ("limit", "rate_limit", "bandwidth"):
                x = getattr(m, k)
                if x is not None and np.ndim(x) and np.shape(x)[-1] != n:
                    raise DimensionError(f"actuators.{k} has {np.shape(x)[-1]} entries, the arm has {n} joints")

        def joint(name, default):
            return np.stack([np.broadcast_to(default if getattr(m, name) is None else getattr(m, name), (n,))
                             for m in ms]).astype(float)

        self.limit = joint("limit", np.inf)
        self.saturates = bool(np.isfinite(self.limit).any())
        self.max_step = joint("rate_limit", np.inf) * period
        self.rate_limited = bool(np.isfinite(self.max_step).any())
        bw = joint("bandwidth", np.inf)
        self.lag = np.isfinite(bw)                                # (B, n) joints with a lag
        self.lagged = bool(self.lag.any())
        self.beta = np.where(self.lag, 1.0 - np.exp(-np.where(self.lag, bw, 0.0) * dt), 1.0)
        self.ideal = not (self.saturates or self.rate_limited or self.lagged)

    def initial_state(self) -> ActuatorState:
        z = np.zeros((self.B, self.n))
        return ActuatorState(z, z)

    def command(self, state: ActuatorState, u: np.ndarray) -> tuple[np.ndarray, ActuatorState]:
        """Once per control period: the saturated (and rate-limited) command to hold."""
        if not (self.saturates or self.rate_limited):            # the identity
            return u, ActuatorState(u, state.y)
        u_sat = actuator_command(u, state.u_sat, self.limit, self.max_step)
        return u_sat, ActuatorState(u_sat, state.y)

    def deliver(self, state: ActuatorState, u_sat: np.ndarray) -> tuple[np.ndarray, ActuatorState]:
        """Once per plant step: the torque the healthy actuator holds over this step."""
        if not self.lagged:                                       # the identity
            return u_sat, state
        held, y = actuator_deliver(u_sat, state.y, self.beta, self.lag)
        return held, ActuatorState(state.u_sat, y)
