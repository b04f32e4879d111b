"""Recording a run: preallocated histories of the recorded scenarios, one sample every
``record_every`` control periods, turned into :class:`~dsmc_pin.results.SimulationResult`
objects when the run ends.  Separate from simulating (Drake's logger idea): the loop's
recorder stage (:func:`record_row`) copies what the other stages put on the bus; this
module only stores and hands back."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from . import bus as S
from .faults import FaultBank
from .jit import kernel
from .results import SimulationResult

__all__ = ["Recorder", "RecorderArgs", "record_row", "SIGNALS"]

#: Per-joint signals recorded every sample: name -> what it is (the bus's first rows, in order).
SIGNALS = {
    "q": "true joint angles, rad", "v": "true joint rates, rad/s",
    "q_meas": "what the sensors output, rad", "v_meas": "what the sensors output, rad/s",
    "q_ref": "reference, rad", "v_ref": "reference rate, rad/s",
    "tau_cmd": "controller command, N·m", "tau_sat": "after saturation and rate limit, N·m",
    "tau_applied": "delivered by the (faulty) actuator, N·m", "disturbance": "u_d, N·m",
}
assert tuple(SIGNALS) == S.RECORDED


class RecorderArgs(NamedTuple):
    """The recorder's kernel arguments: one sample every ``every`` periods of the
    scenarios whose ``row[b]`` >= 0, written in place."""

    every: int                # 0: nothing recorded
    row: np.ndarray           # (B,) int64 the history row of scenario b, −1: not recorded
    signals: np.ndarray       # (S, 10, R, n) the bus's recorded rows
    diag: np.ndarray          # (S, nd, R, n) the controller's diagnostics
    fdi: np.ndarray           # (S, R, n) the diagnosis's codes (size 0: no diagnosis)
    base: np.ndarray          # (S, R, 13) base pose and twist (size 0: fixed base)
    lock: np.ndarray          # (S, R, n) the locks' reaction (size 0: no lock in the run)
    flags: np.ndarray         # (S, F) activity of every fault
    stored: np.ndarray        # (B,) int64 samples stored per scenario
    start: np.ndarray         # (B, 13) the base's pose and twist at the period's start (size 0: fixed base)


@kernel
def record_row(b, k, jj, R, bus, D, codes, flags, first):
    """Period k of scenario b (fault-table row jj of its first plant step): its sample,
    if one is due: the bus's recorded rows, the controller's diagnostics D[:, b], the
    diagnosis's codes, the base's state at the period's start, the locks' reaction and
    the activity of the scenario's faults (flat[first[b]:first[b + 1]])."""
    r = R.row[b]
    if R.every == 0 or r < 0 or k % R.every != 0:
        return
    i = k // R.every
    n = bus.shape[2]
    for s in range(S.N_RECORDED):
        for j in range(n):
            R.signals[i, s, r, j] = bus[s, b, j]
    for s in range(R.diag.shape[1]):
        for j in range(n):
            R.diag[i, s, r, j] = D[s, b, j]
    if R.fdi.size:
        for j in range(n):
            R.fdi[i, r, j] = codes[b, j]
    if R.base.size:
        for j in range(13):
            R.base[i, r, j] = R.start[b, j]
    if R.lock.size:
        for j in range(n):
            R.lock[i, r, j] = bus[S.LOCK, b, j]
    for f in range(first[b], first[b + 1]):
        R.flags[i, f] = flags[jj, f]
    R.stored[b] = i + 1


class Recorder:
    """Histories (samples, R, ·) of the R recorded scenarios ``idx`` of a batch of B.

    ``diag_names``: the controller's diagnostics (rows of its D); ``codes``: record the
    diagnosis's codes (as the diagnostic ``fdi_code``); ``base``: a floating base's pose
    and twist; ``lock``: the locks' reaction (a run with a locked joint)."""

    def __init__(self, idx, periods: int, every: int, n: int, n_faults: int, B: int, *,
                 diag_names: Sequence[str] = (), codes: bool = False, base: bool = False, lock: bool = False):
        self.idx = np.asarray(idx, dtype=np.int64)
        self.every = every
        self.on = bool(every) and self.idx.size > 0
        S_ = -(-periods // every) if self.on else 0
        R = self.idx.size if self.on else 0
        row = np.full(B, -1, dtype=np.int64)
        if self.on:
            row[self.idx] = np.arange(R)
        self.diag_names = tuple(diag_names)
        z = np.zeros((0, 0, 0))
        self.args = RecorderArgs(
            every if self.on else 0, row, np.zeros((S_, S.N_RECORDED, R, n)),
            np.zeros((S_, len(self.diag_names), R, n)), np.zeros((S_, R, n)) if codes and self.on else z,
            np.zeros((S_, R, 13)) if base and self.on else z, np.zeros((S_, R, n)) if lock and self.on else z,
            np.zeros((S_, n_faults), dtype=np.bool_), np.zeros(B, dtype=np.int64),
            np.zeros((B, 13)) if base and self.on else np.zeros((B, 0)))

    def result(self, b: int, bank: FaultBank, meta: dict, Tc: float, joint_names,
               estimate_keys: Sequence[str]) -> SimulationResult:
        A = self.args
        r = int(A.row[b])
        count = int(A.stored[b]) if r >= 0 else 0
        n = A.signals.shape[3]
        sl = slice(0, count)
        fidx = [i for i, (bb, _) in enumerate(bank.flat) if bb == b]

        def take(x):
            return x[sl, r].copy() if r >= 0 else np.zeros((0,) + x.shape[2:])

        sig = {k: take(A.signals[:, s]) if A.signals.shape[0] else np.zeros((0, n)) for s, k in enumerate(SIGNALS)}
        diag = {k: take(A.diag[:, s]) for s, k in enumerate(self.diag_names)}
        if A.fdi.size:
            diag["fdi_code"] = take(A.fdi)
        est_keys = set(estimate_keys) or {"k_hat", "d_hat"}
        est = {k: v for k, v in diag.items() if k in est_keys}
        sliding = {k: v for k, v in diag.items() if k not in est_keys}
        extra = {"q_meas": sig.pop("q_meas"), "v_meas": sig.pop("v_meas"), "tau_sat": sig.pop("tau_sat")}
        if A.base.size:
            both = take(A.base)
            extra["base_pose"], extra["base_twist"] = both[..., :7].copy(), both[..., 7:].copy()
        if A.lock.size:
            extra["lock_torque"] = take(A.lock)
        t = (np.arange(count) * self.every) * Tc          # k · Tc with k = i · record_every
        return SimulationResult(
            t=t, fault_active=A.flags[sl][:, fidx].copy() if r >= 0 else np.zeros((0, len(fidx)), bool),
            fault_joints=np.array([bank.flat[i][1].joint for i in fidx], dtype=int),
            fault_labels=[bank.flat[i][1].label(joint_names) for i in fidx], estimates=est, sliding=sliding,
            meta=meta, signals=extra, **sig)
