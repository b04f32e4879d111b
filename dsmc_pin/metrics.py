"""Performance metrics, accumulated online over a batch (one implementation for all paths).

The simulator feeds :class:`MetricsAccumulator` one sample per control period, so a
campaign of any size keeps O(B) numbers in memory, never trajectories.  The same
accumulator run over a recorded result (:func:`metrics_from_result`) gives the same
numbers, which the tests check.

Definitions (e = q − q_d, all angles in rad, torques in N·m, times in s):

* ``rms_error``: per joint, sqrt(mean e²) over the run.
* ``max_abs_torque``: per joint, max |u| of the commanded torque.
* ``steady_max_error``: per joint, max |e| from ``steady_from`` (2 s) to the first fault
  onset (or the end).
* ``faults``: one entry per fault: ``joint``, ``type``, ``onset``, ``peak_error`` (max over
  joints of |e| from the onset to the next later onset or the end) and
  ``recovery_time`` (seconds from the onset until max over joints of |e| stays below
  ``threshold`` (0.01) up to the next onset or the end; 0 if it never left, null if it
  never came back).
* ``torque_total_variation``: per joint, Σ|u_k − u_{k−1}| divided by the run time (N·m/s).
* ``k_hat_final``: the controller's last fault-factor estimate (null if it has none).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["MetricsConfig", "MetricsAccumulator", "metrics_from_result"]


@dataclass(frozen=True)
class MetricsConfig:
    steady_from: float = 2.0
    threshold: float = 0.01


class MetricsAccumulator:
    """Online metrics for B scenarios; ``faults[b]`` lists scenario b's (resolved) faults."""

    def __init__(self, B: int, n: int, faults: Sequence[Sequence], period: float,
                 config: MetricsConfig = MetricsConfig()):
        self.B, self.n, self.T, self.cfg = B, n, period, config
        self.sum_e2 = np.zeros((B, n))
        self.count = np.zeros(B)
        self.max_tau = np.zeros((B, n))
        self.steady = np.zeros((B, n))
        self.tv = np.zeros((B, n))
        self.prev_tau = None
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
        self.k_hat = None
        self.t_last = np.zeros(B)

    def update(self, t: float, e: np.ndarray, tau: np.ndarray, active: np.ndarray, k_hat=None) -> None:
        """One sample at time t: errors and commanded torques (B, n); ``active`` (B,) bool."""
        a = active[:, None]
        abs_e = np.abs(e)
        self.sum_e2 += np.where(a, e * e, 0.0)
        self.count += active
        self.max_tau = np.where(a, np.maximum(self.max_tau, np.abs(tau)), self.max_tau)
        in_steady = active & (t >= self.cfg.steady_from - 1e-12) & (t < self.first_onset)
        self.steady = np.where(in_steady[:, None], np.maximum(self.steady, abs_e), self.steady)
        if self.prev_tau is not None:
            self.tv += np.where(a, np.abs(tau - self.prev_tau), 0.0)
        self.prev_tau = tau.copy()
        self.t_last = np.where(active, t, self.t_last)
        if self.fault_b.size:
            emax = abs_e.max(axis=1)[self.fault_b]
            in_win = (t >= self.f_onset - 1e-12) & (t < self.f_wend - 1e-12) & active[self.fault_b]
            self.peak = np.where(in_win, np.maximum(self.peak, emax), self.peak)
            self.last_exceed = np.where(in_win & (emax >= self.cfg.threshold), t, self.last_exceed)
            self.last_in_window = np.where(in_win, t, self.last_in_window)
        if k_hat is not None:
            self.k_hat = np.where(a, k_hat, self.k_hat) if self.k_hat is not None else k_hat.copy()

    def finish(self, b: int, duration: float) -> dict:
        """Metrics of scenario b as a JSON-ready dict (run time ``duration`` s)."""
        cnt = max(self.count[b], 1)
        faults = []
        for i in np.flatnonzero(self.fault_b == b):
            f = self.fault_objs[i]
            if np.isnan(self.last_in_window[i]):
                rec, peak = None, None   # the run ended (or diverged) before this onset
            else:
                peak = float(self.peak[i])
                if np.isnan(self.last_exceed[i]):
                    rec = 0.0
                elif self.last_exceed[i] >= self.last_in_window[i] - 1e-12:
                    rec = None
                else:
                    rec = float(self.last_exceed[i] + self.T - f.onset)
            faults.append({"joint": int(f.joint), "type": f.kind, "onset": float(f.onset),
                           "peak_error": peak, "recovery_time": rec})
        return {
            "rms_error": np.sqrt(self.sum_e2[b] / cnt).tolist(),
            "max_abs_torque": self.max_tau[b].tolist(),
            "steady_max_error": self.steady[b].tolist(),
            "faults": faults,
            "torque_total_variation": (self.tv[b] / max(duration, 1e-300)).tolist(),
            "k_hat_final": None if self.k_hat is None else self.k_hat[b].tolist(),
        }


def metrics_from_result(result, config: MetricsConfig = MetricsConfig()) -> dict:
    """Recompute the metrics from a recorded result (same definitions, for checking)."""
    from .faults import fault_from_dict

    faults = [fault_from_dict(d) for d in result.meta["faults"]]
    T = result.meta["control_dt"] * result.meta["record_every"]
    acc = MetricsAccumulator(1, result.n, [faults], T, config)
    k_hat = result.estimates.get("k_hat")
    act = np.ones(1, dtype=bool)
    for i, t in enumerate(result.t):
        acc.update(float(t), (result.q[i] - result.q_ref[i])[None], result.tau_cmd[i][None], act,
                   None if k_hat is None else k_hat[i][None])
    return acc.finish(0, result.meta["duration_run"])
