"""Plain-numpy references of the sensor, actuator and fault stages.

These are the numpy implementations the package used before the stages' per-period
arithmetic became numba kernels (``git show b736606:dsmc_pin/sensors.py``,
``actuators.py``, ``faults.py``), kept here as independent references: whole-array numpy
expressions of each module's equations, sharing no per-period code with the kernels.
They reuse the package's model classes (``Sensors``, ``Actuators``: validation), the
noise tabulation (``BlockNoise``, a pure function of time, not a per-period rule) and
the fault table (``FaultBank.table``), and compute every per-period step themselves.

* :class:`RefSensorBank` and :class:`RefActuatorBank` have the package banks' calls
  (``initial_state``, ``measure``, ``noise_table``; ``initial_state``, ``command``,
  ``deliver``) and build their own parameter arrays from the models.
* :func:`ref_apply_effect` is ``FaultBank.apply_effect``.

One behaviour differs on purpose, and the tests account for it: in a batch where some
scenarios have an actuator lag and others none, the old ``deliver`` lagged every joint
by β = 1 (so a lag-free joint held the previous plant step's torque, not the one it has
alone).  The kernel holds a lag-free joint's command, as a lag-free run alone does; a
reference evaluated on each scenario alone is the reference for such a batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from dsmc_pin.actuators import Actuators
from dsmc_pin.faults import FaultEffect
from dsmc_pin.sensors import Sensors
from dsmc_pin.signals import BlockNoise
from reference import check_rows

__all__ = ["RefSensorBank", "RefSensorState", "RefActuatorBank", "RefActuatorState", "ref_apply_effect"]


class RefSensorState(NamedTuple):
    q_prev: np.ndarray        # (B, n) last quantised position, rad
    v_filt: np.ndarray        # (B, n) last differentiated velocity, rad/s
    line_q: np.ndarray        # (L + 1, B, n) measurements of the last L + 1 periods
    line_v: np.ndarray
    k: int                    # periods measured so far


class RefSensorBank:
    """The sensor models of B scenarios (None = ideal), evaluated on (B, n) arrays."""

    def __init__(self, models: Sequence[Sensors | None], n: int, period: float):
        self.B, self.n, self.T = len(models), n, float(period)
        self.ideal = all(m is None or m.ideal for m in models)
        ms = [m if m is not None else Sensors() for m in models]

        def joint(name):
            return np.stack([np.broadcast_to(np.asarray(getattr(m, name), dtype=float), (n,)) for m in ms])

        self.q_std, self.v_std, self.q_bias, self.v_bias = (joint(k) for k in ("q_std", "v_std", "q_bias", "v_bias"))
        counts = np.stack([np.broadcast_to(np.inf if m.counts_per_rev is None else m.counts_per_rev, (n,))
                           for m in ms]).astype(float)
        self.quantised = bool(np.isfinite(counts).any())
        self.step = np.where(np.isfinite(counts), 2.0 * np.pi / counts, 0.0)      # Δ, rad (0: none)
        self.diff = np.array([m.velocity == "differentiated" for m in ms])[:, None]
        self.any_diff = bool(self.diff.any())
        self.alpha = np.array([np.exp(-m.velocity_bandwidth * self.T) for m in ms])[:, None]
        self.latency = np.array([m.latency for m in ms], dtype=np.intp)
        self.L = int(self.latency.max(initial=0))
        self.noisy = bool(self.q_std.any() or self.v_std.any())
        self._noise = BlockNoise(np.concatenate([self.q_std, self.v_std], axis=1),
                                 [m.seed for m in ms], self.T) if self.noisy else None

    def noise_table(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray] | None:
        if self._noise is None:
            return None
        x = self._noise.table(np.arange(k0, k1) * self.T)
        if x.ndim == 2:
            x = x[:, None]
        return x[..., :self.n], x[..., self.n:]

    def _sample(self, q, v, nq, nv):
        qm = q if nq is None else q + nq
        if self.quantised:
            qm = np.where(self.step > 0, self.step * np.round(qm / np.where(self.step > 0, self.step, 1.0)), qm)
        qm = qm + self.q_bias
        vm = (v if nv is None else v + nv) + self.v_bias
        return qm, vm

    def initial_state(self, q0, v0, noise=None):
        nq, nv = (None, None) if noise is None else noise
        qm, vm = self._sample(q0, v0, nq, nv)
        if self.any_diff:
            vm = np.where(self.diff, v0, vm)
        line_q = np.broadcast_to(qm, (self.L + 1,) + qm.shape).copy()
        line_v = np.broadcast_to(vm, (self.L + 1,) + vm.shape).copy()
        return RefSensorState(qm, vm, line_q, line_v, 1), qm, vm

    def measure(self, state: RefSensorState, q, v, noise=None):
        check_rows(self.B, self.n, q, v)
        nq, nv = (None, None) if noise is None else noise
        qm, vm = self._sample(q, v, nq, nv)
        v_filt = state.v_filt
        if self.any_diff:
            v_diff = self.alpha * state.v_filt + (1.0 - self.alpha) * (qm - state.q_prev) / self.T
            vm = np.where(self.diff, v_diff, vm)
            v_filt = vm
        if self.L == 0:
            return qm, vm, RefSensorState(qm, v_filt, state.line_q, state.line_v, state.k + 1)
        slot = state.k % (self.L + 1)
        line_q, line_v = state.line_q.copy(), state.line_v.copy()
        line_q[slot], line_v[slot] = qm, vm
        assert np.all((self.latency >= 0) & (self.latency <= self.L)), self.latency   # within the delay line
        read = np.maximum(state.k - self.latency, 0) % (self.L + 1)
        cols = np.arange(self.B)
        return (line_q[read, cols], line_v[read, cols],
                RefSensorState(qm, v_filt, line_q, line_v, state.k + 1))


class RefActuatorState(NamedTuple):
    u_sat: np.ndarray
    y: np.ndarray


class RefActuatorBank:
    """The (resolved) actuator models of B scenarios on (B, n) arrays."""

    def __init__(self, models: Sequence[Actuators | None], n: int, period: float, dt: float):
        self.B, self.n = len(models), n
        ms = [m if m is not None else Actuators() for m in models]

        def joint(name, default):
            return np.stack([np.broadcast_to(default if getattr(m, name) is None else getattr(m, name), (n,))
                             for m in ms]).astype(float)

        self.limit = joint("limit", np.inf)
        self.saturates = bool(np.isfinite(self.limit).any())
        self.max_step = joint("rate_limit", np.inf) * period
        self.rate_limited = bool(np.isfinite(self.max_step).any())
        bw = joint("bandwidth", np.inf)
        self.lagged = bool(np.isfinite(bw).any())
        self.beta = np.where(np.isfinite(bw), 1.0 - np.exp(-np.where(np.isfinite(bw), bw, 0.0) * dt), 1.0)
        self.ideal = not (self.saturates or self.rate_limited or self.lagged)

    def initial_state(self) -> RefActuatorState:
        z = np.zeros((self.B, self.n))
        return RefActuatorState(z, z)

    def command(self, state: RefActuatorState, u):
        check_rows(self.B, self.n, u)
        u_sat = np.minimum(np.maximum(u, -self.limit), self.limit) if self.saturates else u
        if self.rate_limited:
            u_sat = state.u_sat + np.clip(u_sat - state.u_sat, -self.max_step, self.max_step)
            assert np.all(np.abs(u_sat - state.u_sat) <= self.max_step * (1 + 1e-12)), "rate limit"
        return u_sat, RefActuatorState(u_sat, state.y)

    def deliver(self, state: RefActuatorState, u_sat):
        check_rows(self.B, self.n, u_sat)
        if not self.lagged:
            return u_sat, state
        y = state.y
        assert np.all((self.beta > 0.0) & (self.beta <= 1.0)), self.beta   # a stable first-order lag
        return y, RefActuatorState(state.u_sat, y + self.beta * (u_sat - y))


def ref_apply_effect(effect: FaultEffect, i: int, u: np.ndarray) -> np.ndarray:
    """u_f at row i of a fault table for torques ``u`` (B, n)."""
    check_rows(*effect.gain.shape[1:], u)
    uf = effect.gain[i] * u + effect.bias[i]
    assert np.all((effect.gain[i] >= 0.0) & (effect.gain[i] <= 1.0)), effect.gain[i]   # 0 <= k <= 1 (eq. 2)
    if effect.stuck is not None:
        assert effect.stuck.dtype == np.bool_, effect.stuck.dtype         # a mask, not torques
        uf = np.where(effect.stuck[i], effect.stuck_torque[i], uf)
    return uf
