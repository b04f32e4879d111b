"""Performance metrics, accumulated online over a batch (one implementation for all paths).

The simulator feeds :class:`MetricsAccumulator` one sample per control period, so a
campaign of any size keeps O(B) numbers in memory, never trajectories.  The same
accumulator run over a recorded result (:func:`metrics_from_result`) gives the same
numbers, which the tests check.

Definitions (e = q − q_d, all angles in rad, torques in N·m, times in s):

* ``rms_error``: per joint, sqrt(mean e²) over the run.
* ``max_abs_torque``: per joint, max |u| of the commanded torque;
  ``max_abs_applied_torque``: of the torque the (faulty) actuator applied (N·m).
* ``steady_max_error``: per joint, max |e| from ``steady_from`` (2 s) to the first fault
  onset (or the end); null when that window is empty (a run shorter than 2 s, or a
  fault at or before 2 s).
* ``faults``: one entry per fault: ``joint``, ``type``, ``onset``, ``peak_error`` (max over
  joints of |e| from the onset to the next later onset or the end) and
  ``recovery_time`` (seconds from the onset until max over joints of |e| comes back
  below ``threshold`` (0.01) *for good*: it must then stay below it up to the end of the
  fault's window (the next onset or the end of the run), and that stay must last at
  least ``dwell`` (0.5 s); 0 if it never left the band, null if it never came back or
  came back only for the last moments of the window, less than ``dwell`` before its
  end: a final dip is not a recovery).
  Each fault entry also has ``joint_name``, ``pre_fault_band`` (twice the largest |e|
  over joints in the second before the onset, rad), ``recovery_time_relative`` (as
  ``recovery_time`` with that band as the threshold: back within 2× the pre-fault
  error) and ``k_hat_settle_time`` (for faults with a gain: seconds from the onset until
  |k̂ − k| <= 5 % of k (0.05 absolute for k = 0) on the faulted joint for the rest of the
  window; null if it never settles or the controller has no k̂).  Both follow the
  ``recovery_time`` rule: the condition must hold from that time to the window's end,
  for at least ``dwell``.
  In samples: with the last violating sample at t_x and the window's last sample at
  t_w (period T), the time is t_x + T − onset if t_w − t_x >= dwell, else null.
* ``final_max_error``: per joint, max |e| over the run's final window, the last
  ``final_window`` (1 s) of the run (null when the run ended, e.g. diverged, before
  it); ``final_from`` is the window's start, s (null if the accumulator was given no
  run end).
* ``torque_total_variation``: per joint, Σ|u_k − u_{k−1}| divided by the run time (N·m/s).
* ``max_torque_step``, ``max_applied_torque_step``: per joint, the largest per-period
  change |u_k − u_{k−1}| of the commanded and of the applied torque (N·m).
* ``k_hat_final``: the controller's last fault-factor estimate (null if it has none).
* ``k_hat_steady_min``, ``k_hat_steady_max``: per joint, the range of k̂ over the
  steady window of ``steady_max_error`` (null without k̂ or without a sample there): a
  healthy arm's estimate should stay near 1 and never reach k_min or k_max (issue 19).
* ``k_hat_held`` (added by :func:`dsmc_pin.outcomes.outcomes` for a controller that
  reports ``k_held``, the DSMC): per joint, whether the law used its estimate at the end
  ("estimated") or held it ("held: low excitation", "held: not confident").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import ParameterError
from .jit import kernel

__all__ = ["MetricsConfig", "MetricsAccumulator", "MetricsBuffer", "metrics_from_result"]

#: Seconds before an onset over which the pre-fault error band is measured.
PRE_FAULT_WINDOW = 1.0
#: Relative tolerance of k̂ around the true k for ``k_hat_settle_time``.
K_HAT_TOLERANCE = 0.05


@dataclass(frozen=True)
class MetricsConfig:
    """steady_from : s, start of the steady window.  threshold : rad (m for a prismatic
    joint), absolute recovery band.  dwell : s, how long the error must stay within the
    band, up to the end of the fault's window, for a recovery (and k̂ within its
    tolerance for a settling).  final_window : s, the length of the run's final window
    (``final_max_error``; the window :func:`dsmc_pin.verdict.judge` judges)."""

    steady_from: float = 2.0
    threshold: float = 0.01
    dwell: float = 0.5
    final_window: float = 1.0

    def __post_init__(self):
        for name in ("steady_from", "threshold", "dwell", "final_window"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v):
                raise ParameterError(f"metrics.{name} must be a finite number, got {v!r}")
        if self.steady_from < 0:
            raise ParameterError(f"metrics.steady_from must be >= 0 s, got {self.steady_from!r}")
        if self.threshold <= 0:
            raise ParameterError(f"metrics.threshold must be > 0 rad, got {self.threshold!r}")
        if self.dwell < 0:
            raise ParameterError(f"metrics.dwell must be >= 0 s, got {self.dwell!r}")
        if self.final_window <= 0:
            raise ParameterError(f"metrics.final_window must be > 0 s, got {self.final_window!r}")


class MetricsBuffer:
    """The samples of one block of control periods, handed to the accumulator at once."""

    def __init__(self, K: int, B: int, n: int):
        self.t = np.empty(K)
        self.E, self.TAU, self.TAU_A = (np.empty((K, B, n)) for _ in range(3))
        self.K_HAT = np.empty((K, B, n))
        self.K_TRUE = np.ones((K, B, n))
        self.ACTIVE = np.ones((K, B), dtype=bool)
        self.has_k_hat = self.has_k_true = False
        self.count = 0

    def store(self, i, t, q, q_ref, tau, tau_applied, k_hat=None, k_true=None, active=None) -> None:
        """Sample i of the block: time t, the error e = q − q_ref, the commanded and applied
        torques, k̂ and the true effectiveness (None: not known), the activity (B,)."""
        self.t[i] = t
        has_k = k_hat is not None
        if has_k:
            self.has_k_hat = True
        has_kt = k_true is not None
        if has_kt:
            self.has_k_true = True
        _store(i, q, q_ref, tau, tau_applied, k_hat if has_k else tau, k_true if has_kt else tau, has_k, has_kt,
               self.has_k_true, self.E, self.TAU, self.TAU_A, self.K_HAT, self.K_TRUE)
        if active is not None:
            self.ACTIVE[i] = active


@kernel
def _store(i, q, q_ref, tau, tau_a, k_hat, k_true, has_k, has_kt, fill_kt, E, TAU, TAU_A, K_HAT, K_TRUE):
    """One sample of :meth:`MetricsBuffer.store` (k_true: 1 where not given once it was)."""
    B, n = q.shape
    for b in range(B):
        for j in range(n):
            E[i, b, j] = q[b, j] - q_ref[b, j]
            TAU[i, b, j], TAU_A[i, b, j] = tau[b, j], tau_a[b, j]
            if has_k:
                K_HAT[i, b, j] = k_hat[b, j]
            if has_kt:
                K_TRUE[i, b, j] = k_true[b, j]
            elif fill_kt:
                K_TRUE[i, b, j] = 1.0


class MetricsAccumulator:
    """Online metrics for B scenarios; ``faults[b]`` lists scenario b's (resolved) faults.

    Samples come one at a time (:meth:`update`) or as a block of consecutive samples
    (:meth:`update_block`, what the simulator uses: it buffers a block of control
    periods and hands it over at once).  Both give the same numbers bit for bit: sums
    are accumulated in sample order (``np.add.accumulate``), maxima are exact in any
    order.
    """

    def __init__(self, B: int, n: int, faults: Sequence[Sequence], period: float,
                 config: MetricsConfig = MetricsConfig(), final_from: float = np.inf, *,
                 end: float | None = None):
        """``end``: the run's planned end, s; the final window is then
        [end − config.final_window, end).  Without it, ``final_from`` (s) starts the
        final window (inf: no final window)."""
        self.B, self.n, self.T, self.cfg = B, n, period, config
        self.final_from = final_from if end is None else max(0.0, float(end) - config.final_window)
        self.final = np.zeros((B, n))
        self.final_count = np.zeros(B, dtype=np.int64)
        self.sum_e2 = np.zeros((B, n))
        self.count = np.zeros(B)
        self.max_tau = np.zeros((B, n))
        self.steady = np.zeros((B, n))
        self.steady_count = np.zeros(B, dtype=np.int64)
        self.tv = np.zeros((B, n))
        self.prev_tau: np.ndarray | None = None
        self.first_onset = np.array([min((f.onset for f in fs), default=np.inf) for fs in faults])
        flat = [(b, f) for b, fs in enumerate(faults) for f in fs]
        self.fault_b = np.array([b for b, _ in flat], dtype=int)
        self.fault_objs = [f for _, f in flat]
        self.f_onset = np.array([f.onset for f in self.fault_objs], dtype=float)
        ends = []
        for b, f in flat:
            later = [g.onset for g in faults[b] if g.onset > f.onset]
            ends.append(min(later) if later else np.inf)
        self.f_wend = np.array(ends, dtype=float)
        F = len(flat)
        self.peak = np.zeros(F)
        self.last_exceed = np.full(F, np.nan)
        self.last_in_window = np.full(F, np.nan)
        self.k_hat: np.ndarray | None = None
        self.k_lo = np.full((B, n), np.inf)      # k̂'s range over the steady window
        self.k_hi = np.full((B, n), -np.inf)
        self.t_last = np.zeros(B)
        self.max_step = np.zeros((B, n))
        self.max_step_applied = np.zeros((B, n))
        self.max_applied = np.zeros((B, n))
        self.prev_tau_applied: np.ndarray | None = None
        self.f_joint = np.array([int(f.joint) for f in self.fault_objs], dtype=int)
        self.f_has_gain = np.array([f.role == "gain" for f in self.fault_objs], dtype=bool)
        self.pre_max = np.zeros(F)
        self.last_exceed_rel = np.full(F, np.nan)
        self.last_k_out = np.full(F, np.nan)
        self.k_seen = np.zeros(F, dtype=bool)

    def buffer(self, K: int) -> MetricsBuffer:
        """A buffer for K control periods (see :meth:`update_buffer`)."""
        return MetricsBuffer(K, self.B, self.n)

    def update_buffer(self, buf: MetricsBuffer, active: np.ndarray | None = None) -> None:
        """Consume the ``buf.count`` samples of a buffer, then empty it.

        ``active`` (B,) is the activity after the block: a scenario that retired during
        it keeps the samples up to its retirement (``buf.ACTIVE`` rows).
        """
        c = buf.count
        if c:
            self.update_block(buf.t[:c], buf.E[:c], buf.TAU[:c], buf.ACTIVE[:c] if not buf.ACTIVE[:c].all() else None,
                              buf.K_HAT[:c] if buf.has_k_hat else None, tau_applied=buf.TAU_A[:c],
                              k_true=buf.K_TRUE[:c] if buf.has_k_true else None)
        buf.count = 0
        buf.ACTIVE[:] = True if active is None else active[None, :]

    def update(self, t: float, e: np.ndarray, tau: np.ndarray, active: np.ndarray, k_hat=None) -> None:
        """One sample at time t: errors and commanded torques (B, n); ``active`` (B,) bool."""
        self.update_block(np.array([t], dtype=float), e[None], tau[None], np.asarray(active)[None],
                          None if k_hat is None else k_hat[None])

    def update_block(self, t: np.ndarray, E: np.ndarray, TAU: np.ndarray, ACTIVE: np.ndarray | None = None,
                     K_HAT: np.ndarray | None = None, *, tau_applied: np.ndarray | None = None,
                     k_true: np.ndarray | None = None) -> None:
        """K consecutive samples at once: times (K,), errors and commanded torques
        (K, B, n), activity (K, B) bool (None: all active), estimates k̂ (K, B, n) or
        None, applied torques (K, B, n) or None, the true fault gain K (K, B, n) or None
        (healthy).

        Equal to K calls of :meth:`update`; the arrays are not kept (the caller may reuse them).
        """
        Kb = t.shape[0]
        abs_e = np.abs(E)
        a = None if ACTIVE is None else ACTIVE[:, :, None]
        # Σ e², in sample order: the first row carries the running sum.
        X = E * E if a is None else np.where(a, E * E, 0.0)
        X[0] += self.sum_e2
        self.sum_e2 = np.add.accumulate(X, axis=0)[-1].copy()
        self.count = self.count + (Kb if ACTIVE is None else ACTIVE.sum(axis=0))
        abs_tau = np.abs(TAU)
        m = abs_tau.max(axis=0) if a is None else np.where(a, abs_tau, 0.0).max(axis=0)
        self.max_tau = np.maximum(self.max_tau, m)     # |u| >= 0: masked samples add nothing
        in_steady = (t >= self.cfg.steady_from - 1e-12)[:, None] & (t[:, None] < self.first_onset)
        if ACTIVE is not None:
            in_steady &= ACTIVE
        if in_steady.any():
            self.steady_count = self.steady_count + in_steady.sum(axis=0)
            self.steady = np.maximum(self.steady, np.where(in_steady[:, :, None], abs_e, 0.0).max(axis=0))
            if K_HAT is not None:
                self.k_lo = np.minimum(self.k_lo, np.where(in_steady[:, :, None], K_HAT, np.inf).min(axis=0))
                self.k_hi = np.maximum(self.k_hi, np.where(in_steady[:, :, None], K_HAT, -np.inf).max(axis=0))
        in_final = (t >= self.final_from - 1e-12)[:, None] & np.ones((1, self.B), dtype=bool)
        if ACTIVE is not None:
            in_final &= ACTIVE
        if in_final.any():
            self.final_count = self.final_count + in_final.sum(axis=0)
            self.final = np.maximum(self.final, np.where(in_final[:, :, None], abs_e, 0.0).max(axis=0))
        # Σ |u_k − u_{k−1}|, in sample order.
        if self.prev_tau is None:
            D, start = np.abs(TAU[1:] - TAU[:-1]), 1
        else:
            D, start = np.abs(TAU - np.concatenate([self.prev_tau[None], TAU[:-1]])), 0
        if D.shape[0]:
            if a is not None:
                D = np.where(a[start:], D, 0.0)
            self.max_step = np.maximum(self.max_step, D.max(axis=0))
            D[0] += self.tv
            self.tv = np.add.accumulate(D, axis=0)[-1].copy()
        self.prev_tau = TAU[-1].copy()
        if tau_applied is not None:
            abs_a = np.abs(tau_applied)
            self.max_applied = np.maximum(self.max_applied, abs_a.max(axis=0) if a is None
                                          else np.where(a, abs_a, 0.0).max(axis=0))
            if self.prev_tau_applied is None:
                DA, sa = np.abs(tau_applied[1:] - tau_applied[:-1]), 1
            else:
                DA, sa = np.abs(tau_applied - np.concatenate([self.prev_tau_applied[None], tau_applied[:-1]])), 0
            if DA.shape[0]:
                if a is not None:
                    DA = np.where(a[sa:], DA, 0.0)
                self.max_step_applied = np.maximum(self.max_step_applied, DA.max(axis=0))
            self.prev_tau_applied = tau_applied[-1].copy()
        act = np.ones((Kb, self.B), dtype=bool) if ACTIVE is None else ACTIVE
        self.t_last = _last_where(act, t, self.t_last)
        if self.fault_b.size:
            self._update_faults(t, abs_e, act, K_HAT, k_true)
        if K_HAT is not None:
            self._update_k_hat(K_HAT, ACTIVE)

    def _update_k_hat(self, K_HAT: np.ndarray, ACTIVE: np.ndarray | None) -> None:
        """k̂ of each scenario at its last active sample of K_HAT (K, B, n) (part of :meth:`update_block`)."""
        if self.k_hat is None:
            self.k_hat = K_HAT[0].copy()
        if ACTIVE is None:
            self.k_hat = K_HAT[-1].copy()
        else:
            last = _last_index(ACTIVE)
            seen = last >= 0
            self.k_hat = np.where(seen[:, None], K_HAT[np.maximum(last, 0), np.arange(self.B)], self.k_hat)

    def _update_faults(self, t: np.ndarray, abs_e: np.ndarray, act: np.ndarray, K_HAT: np.ndarray | None,
                       k_true: np.ndarray | None) -> None:
        """The per-fault part of :meth:`update_block` (called when there are faults): times
        (K,), |e| (K, B, n), activity (K, B) bool, estimates k̂ and the true gain (K, B, n) or None."""
        emax = abs_e.max(axis=2)[:, self.fault_b]                      # (K, F)
        in_win = ((t[:, None] >= self.f_onset - 1e-12) & (t[:, None] < self.f_wend - 1e-12)
                  & act[:, self.fault_b])
        # Pre-fault band: samples of [onset − 1 s, onset) come before any sample of the
        # window, so the band is complete before it is used below.
        in_pre = ((t[:, None] >= self.f_onset - PRE_FAULT_WINDOW - 1e-12) & (t[:, None] < self.f_onset - 1e-12)
                  & act[:, self.fault_b])
        if in_pre.any():
            self.pre_max = np.maximum(self.pre_max, np.where(in_pre, emax, 0.0).max(axis=0))
        if in_win.any():
            self.peak = np.maximum(self.peak, np.where(in_win, emax, 0.0).max(axis=0))
            self.last_exceed = _last_where(in_win & (emax >= self.cfg.threshold), t, self.last_exceed)
            self.last_exceed_rel = _last_where(in_win & (emax >= 2.0 * self.pre_max), t, self.last_exceed_rel)
            self.last_in_window = _last_where(in_win, t, self.last_in_window)
            if K_HAT is not None:
                kh = K_HAT[:, self.fault_b, self.f_joint]                  # (K, F)
                kt = (k_true[:, self.fault_b, self.f_joint] if k_true is not None else np.ones_like(kh))
                tol = np.where(kt > 0, K_HAT_TOLERANCE * kt, K_HAT_TOLERANCE)
                out = in_win & self.f_has_gain & ~(np.abs(kh - kt) <= tol)
                self.last_k_out = _last_where(out, t, self.last_k_out)
                self.k_seen |= in_win.any(axis=0)

    def finish(self, b: int, duration: float, joint_names: Sequence[str] | None = None) -> dict:
        """Metrics of scenario b as a JSON-ready dict (run time ``duration`` s)."""
        cnt = max(self.count[b], 1)
        faults = []
        for i in np.flatnonzero(self.fault_b == b):
            f = self.fault_objs[i]
            dwell = self.cfg.dwell
            if np.isnan(self.last_in_window[i]):
                rec, peak = None, None   # the run ended (or diverged) before this onset
            else:
                peak = float(self.peak[i])
                rec = _recovery(self.last_exceed[i], self.last_in_window[i], self.T, f.onset, dwell)
            rel = settle = band = None
            if peak is not None:
                band = float(2.0 * self.pre_max[i]) if f.onset >= PRE_FAULT_WINDOW else None
                if band is not None:
                    rel = _recovery(self.last_exceed_rel[i], self.last_in_window[i], self.T, f.onset, dwell)
                if self.k_seen[i] and self.f_has_gain[i]:
                    settle = _recovery(self.last_k_out[i], self.last_in_window[i], self.T, f.onset, dwell)
            faults.append({"joint": int(f.joint),
                           "joint_name": None if joint_names is None else str(joint_names[int(f.joint)]),
                           "type": f.kind, "onset": float(f.onset),
                           "peak_error": peak, "recovery_time": rec, "pre_fault_band": band,
                           "recovery_time_relative": rel, "k_hat_settle_time": settle})
        return {
            "rms_error": np.sqrt(self.sum_e2[b] / cnt).tolist(),
            "max_abs_torque": self.max_tau[b].tolist(),
            "max_abs_applied_torque": self.max_applied[b].tolist(),
            # null when the window [steady_from, first onset) holds no sample
            "steady_max_error": self.steady[b].tolist() if self.steady_count[b] else None,
            # per joint, max |e| over the run's final window (null if the run ended before it)
            "final_max_error": self.final[b].tolist() if self.final_count[b] else None,
            "final_from": float(self.final_from) if np.isfinite(self.final_from) else None,
            "faults": faults,
            "torque_total_variation": (self.tv[b] / max(duration, 1e-300)).tolist(),
            "max_torque_step": self.max_step[b].tolist(),
            "max_applied_torque_step": self.max_step_applied[b].tolist(),
            "k_hat_final": None if self.k_hat is None else self.k_hat[b].tolist(),
            # k̂'s range over the steady window (null without k̂ or without a steady sample)
            "k_hat_steady_min": self.k_lo[b].tolist() if self.k_hat is not None and self.steady_count[b] else None,
            "k_hat_steady_max": self.k_hi[b].tolist() if self.k_hat is not None and self.steady_count[b] else None,
        }


def metrics_from_result(result, config: MetricsConfig = MetricsConfig()) -> dict:
    """Recompute the metrics from a recorded result (same definitions, for checking)."""
    from .faults import FaultBank, fault_from_dict

    faults = [fault_from_dict(d) for d in result.meta["faults"]]
    T = result.meta["control_dt"] * result.meta["record_every"]
    acc = MetricsAccumulator(1, result.n, [faults], T, config)
    if len(result.t):
        k_hat = result.estimates.get("k_hat")
        t = np.asarray(result.t, dtype=float)
        k_true = FaultBank([faults], result.n).table(t).gain if faults else None
        acc.update_block(t, (result.q - result.q_ref)[:, None], result.tau_cmd[:, None], None,
                         None if k_hat is None else k_hat[:, None], tau_applied=result.tau_applied[:, None],
                         k_true=k_true)
    return acc.finish(0, result.meta["duration_run"], result.meta.get("joint_names"))


def _recovery(last_out: float, last_in: float, T: float, onset: float, dwell: float = 0.0) -> float | None:
    """Seconds from the onset until a condition held for good: 0 if it never failed in
    the window; else t_x + T − onset, t_x the last sample where it failed, provided it
    then held over the window's remaining samples for at least ``dwell`` s
    (t_w − t_x >= dwell, t_w the window's last sample); None otherwise (it failed at
    the window's last sample, or held only for a final stretch shorter than ``dwell``)."""
    if np.isnan(last_out):
        return 0.0
    if last_out >= last_in - 1e-12 or last_in - last_out < dwell - 1e-9:
        return None
    return float(last_out + T - onset)


def _last_index(mask: np.ndarray) -> np.ndarray:
    """Per column of a (K, M) bool array, the last row index where it is True (−1 if none)."""
    K = mask.shape[0]
    idx = K - 1 - np.argmax(mask[::-1], axis=0)
    return np.where(mask.any(axis=0), idx, -1)


def _last_where(mask: np.ndarray, t: np.ndarray, old: np.ndarray) -> np.ndarray:
    """Per column, t at the last row where ``mask`` is True, else ``old`` (a running "last time")."""
    last = _last_index(mask)
    return np.where(last >= 0, t[np.maximum(last, 0)], old)


# ============================================================================ the loop's metrics stage
from typing import NamedTuple  # noqa: E402

from . import bus as _S  # noqa: E402


class MetricsArgs(NamedTuple):
    """The metrics buffer as kernel arguments (a :class:`MetricsBuffer`'s arrays)."""

    t: np.ndarray             # (K,) s
    E: np.ndarray             # (K, B, n) e = q − q_d, rad
    TAU: np.ndarray           # (K, B, n) command, N·m
    TAU_A: np.ndarray         # (K, B, n) applied torque, N·m
    K_HAT: np.ndarray         # (K, B, n) the controller's k̂ (if khat >= 0)
    K_TRUE: np.ndarray        # (K, B, n) the true gain
    ACTIVE: np.ndarray        # (K, B) bool: a sample was taken
    khat: int                 # the diagnostics row of k̂, −1: none
    wrap: np.ndarray          # (n,) bool: continuous joints, whose error is the angle difference in [−π, π)


@kernel
def metrics_row(b, kk, t, M, bus, D):
    """Sample kk of the block for scenario b (what :meth:`MetricsBuffer.store` stores;
    the block's times are filled in beforehand)."""
    for j in range(bus.shape[2]):
        e = bus[_S.Q, b, j] - bus[_S.QD, b, j]
        if M.wrap[j]:
            e = e - 2.0 * np.pi * np.floor((e + np.pi) / (2.0 * np.pi))
        M.E[kk, b, j] = e
        M.TAU[kk, b, j] = bus[_S.TAU, b, j]
        M.TAU_A[kk, b, j] = bus[_S.UAPP, b, j]
        M.K_TRUE[kk, b, j] = bus[_S.KTRUE, b, j]
        if M.khat >= 0:
            M.K_HAT[kk, b, j] = D[M.khat, b, j]
    M.ACTIVE[kk, b] = True
