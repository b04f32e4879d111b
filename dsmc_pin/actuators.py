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

Each call of the stage is one compiled row kernel, elementwise (:func:`command_row`
once per period, :func:`deliver_row` once per plant step, for scenario b): the one
implementation of these rules.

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

from . import bus as S
from .errors import DimensionError, ParameterError
from .jit import kernel
from .signals import as_joint_array

__all__ = ["Actuators", "ActuatorBank", "ActuatorState", "ActuatorArgs", "command_row", "deliver_row"]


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
    """The stage's memory (what :meth:`ActuatorBank.command` and :meth:`ActuatorBank.deliver`
    return; never modified once returned)."""

    u_sat: np.ndarray         # (B, n) last saturated, rate-limited command, N·m
    y: np.ndarray             # (B, n) lag output, N·m


class ActuatorArgs(NamedTuple):
    """The actuator stage's kernel arguments (parameters and state) for a run."""

    commanding: bool          # any saturation or rate limit
    lagging: bool             # any lag
    limit: np.ndarray         # (B, n) N·m (inf: none)
    max_step: np.ndarray      # (B, n) N·m per period (inf: none)
    lag: np.ndarray           # (B, n) bool: joints with a lag
    beta: np.ndarray          # (B, n) 1 − e^{−ω dt}
    u_sat: np.ndarray         # (B, n) state: the held command, N·m
    y: np.ndarray             # (B, n) state: the lag's output, N·m


# ---------------------------------------------------------------------------- the kernels
@kernel
def command_row(b, A, bus):
    """Once per control period, scenario b: the command (bus row TAU, N·m) saturated at
    ±limit, then rate-limited to |u_sat − u_prev| <= max_step (N·m per period; inf:
    none), into row USAT and the held state.  A NaN command stays NaN (the loop retires
    the scenario), as with numpy's clip."""
    n = bus.shape[2]
    for i in range(n):
        x = bus[S.TAU, b, i]
        if A.commanding:
            lim = A.limit[b, i]
            if x > lim:
                x = lim
            elif x < -lim:
                x = -lim
            r = A.max_step[b, i]
            if r < np.inf:
                d = x - A.u_sat[b, i]
                if d > r:
                    d = r
                elif d < -r:
                    d = -r
                x = A.u_sat[b, i] + d
        A.u_sat[b, i] = x
        bus[S.USAT, b, i] = x


@kernel
def deliver_row(b, A, bus, held):
    """Once per plant step, scenario b: the torque held over this step (``held`` (n,),
    N·m) and the lag's next output.  A lagged joint holds y and advances
    y <- y + β (u_sat − y), β = 1 − e^{−ω dt}; any other joint holds u_sat."""
    n = bus.shape[2]
    for i in range(n):
        u = bus[S.USAT, b, i]
        if A.lagging and A.lag[b, i]:
            held[i] = A.y[b, i]
            A.y[b, i] = A.y[b, i] + A.beta[b, i] * (u - A.y[b, i])
        else:
            held[i] = u
            A.y[b, i] = u


@kernel
def _command_rows(A, bus):
    for b in range(bus.shape[1]):
        command_row(b, A, bus)


@kernel
def _deliver_rows(A, bus, held):
    for b in range(bus.shape[1]):
        deliver_row(b, A, bus, held[b])


class ActuatorBank:
    """The (resolved) actuator models of B scenarios: parameters and state, and
    :meth:`args`, the kernel arguments of a run.

    :meth:`command` and :meth:`deliver` run the stage from Python on (B, n) arrays
    (the loop calls :func:`command_row` and :func:`deliver_row` from its kernels).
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

    def args(self) -> ActuatorArgs:
        """Kernel arguments with a fresh state (the command and the lag start at 0 N·m)."""
        return ActuatorArgs(self.saturates or self.rate_limited, self.lagged, self.limit, self.max_step, self.lag,
                            self.beta, np.zeros((self.B, self.n)), np.zeros((self.B, self.n)))

    def initial_state(self) -> ActuatorState:
        z = np.zeros((self.B, self.n))
        return ActuatorState(z, z)

    def _args(self, state: ActuatorState) -> ActuatorArgs:
        return self.args()._replace(u_sat=np.array(state.u_sat, dtype=float), y=np.array(state.y, dtype=float))

    def command(self, state: ActuatorState, u: np.ndarray) -> tuple[np.ndarray, ActuatorState]:
        """Once per control period: the saturated (and rate-limited) command to hold."""
        A = self._args(state)
        bus = np.zeros((S.NSIG, self.B, self.n))
        bus[S.TAU] = u
        _command_rows(A, bus)
        return bus[S.USAT].copy(), ActuatorState(A.u_sat, np.array(state.y, dtype=float))

    def deliver(self, state: ActuatorState, u_sat: np.ndarray) -> tuple[np.ndarray, ActuatorState]:
        """Once per plant step: the torque the healthy actuator holds over this step."""
        if not self.lagged:                                       # the identity
            return u_sat, state
        A = self._args(state)
        bus = np.zeros((S.NSIG, self.B, self.n))
        bus[S.USAT] = u_sat
        held = np.empty((self.B, self.n))
        _deliver_rows(A, bus, held)
        return held, ActuatorState(np.array(state.u_sat, dtype=float), A.y)
