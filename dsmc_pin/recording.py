"""Recording a run: preallocated histories of the recorded scenarios, one sample every
``record_every`` control periods, turned into :class:`~dsmc_pin.results.SimulationResult`
objects when the run ends.  Separate from simulating (Drake's logger idea): the loop
hands the recorder what each stage produced; the recorder only copies."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .controllers.base import SlotDiagnostics
from .faults import FaultBank
from .jit import kernel
from .results import SimulationResult

__all__ = ["Recorder"]

#: Per-joint signals recorded every sample: name -> what it is.
SIGNALS = {
    "q": "true joint angles, rad", "v": "true joint rates, rad/s",
    "q_meas": "what the sensors output, rad", "v_meas": "what the sensors output, rad/s",
    "q_ref": "reference, rad", "v_ref": "reference rate, rad/s",
    "tau_cmd": "controller command, N·m", "tau_sat": "after saturation and rate limit, N·m",
    "tau_applied": "delivered by the (faulty) actuator, N·m", "disturbance": "u_d, N·m",
}


@kernel
def _store_rows(out, i, rows, x0, x1, x2, x3, x4, x5, x6, x7, x8, x9):
    """out[i, c, r] = x_c[rows[r]] for the ten signals (out: (S, 10, R, n))."""
    for r in range(rows.size):
        b = rows[r]
        for j in range(out.shape[3]):
            out[i, 0, r, j], out[i, 1, r, j], out[i, 2, r, j] = x0[b, j], x1[b, j], x2[b, j]
            out[i, 3, r, j], out[i, 4, r, j], out[i, 5, r, j] = x3[b, j], x4[b, j], x5[b, j]
            out[i, 6, r, j], out[i, 7, r, j], out[i, 8, r, j], out[i, 9, r, j] = x6[b, j], x7[b, j], x8[b, j], x9[b, j]


@kernel
def _store_slots(out, i, rows, X, slots):
    """out[i, s, r] = X[slots[s], rows[r]] (diagnostics that are slots of one array)."""
    for s in range(slots.size):
        for r in range(rows.size):
            for j in range(out.shape[3]):
                out[i, s, r, j] = X[slots[s], rows[r], j]


class Recorder:
    """Histories (samples, R, ·) of the R recorded scenarios ``idx`` of a batch of B."""

    def __init__(self, idx, periods: int, every: int, n: int, n_faults: int, B: int, base: bool = False):
        self.idx = np.asarray(idx, dtype=np.int64)
        self.pos = {int(b): r for r, b in enumerate(idx)}
        self.every = every
        self.on = bool(every) and self.idx.size > 0
        self.all = self.idx.size == B
        S = -(-periods // every) if self.on else 0
        R = self.idx.size
        # One array for the ten signals (one copy per sample), named views of it.
        self.signals = np.zeros((S, len(SIGNALS), R, n))
        self.arrays = {k: self.signals[:, c] for c, k in enumerate(SIGNALS)}
        self.base = np.zeros((S, R, 13)) if base and self.on else None   # pose (7) and twist (6)
        self.lock: np.ndarray | None = None  # (S, R, n) reaction torque of locked joints, once one locks
        self.flags = np.zeros((S, n_faults), dtype=bool)
        self.diag: dict[str, np.ndarray] = {}
        self._slots: tuple | None = None    # (slot indices, (S, k, R, n) block, the diagnostics' index)
        self.shape = (S, R, n)
        self.stored = 0
        self.frozen: dict[int, int] = {}

    def due(self, k: int) -> bool:
        return self.on and k % self.every == 0

    def _rows(self, x):
        return x if self.all else x[self.idx]

    def store(self, k, Q, V, q, v, qm, vm, ref, tau, u_sat, u_applied, dist, flags, diag: Mapping,
              lock=None) -> None:
        i = k // self.every
        _store_rows(self.signals, i, self.idx, q, v, qm, vm, ref[0], ref[1], tau, u_sat, u_applied, dist)
        if self.base is not None:
            self.base[i, :, :7] = self._rows(Q[:, :7])
            self.base[i, :, 7:] = self._rows(V[:, :6])
        if lock is not None:
            if self.lock is None:
                self.lock = np.zeros(self.shape)
            self.lock[i] = self._rows(lock)
        if flags is not None:
            self.flags[i] = flags
        slots = self._slots
        if slots is not None and diag.__class__ is SlotDiagnostics and diag.index is slots[2]:
            _store_slots(slots[1], i, self.idx, diag.array, slots[0])       # the same slots as before
        else:
            self._store_diag(i, diag)
        self.stored = i + 1

    def _store_diag(self, i: int, diag: Mapping) -> None:
        if isinstance(diag, SlotDiagnostics) and len(diag) and self._slots is None and not self.diag:
            slots = np.array(list(diag.index.values()), dtype=np.int64)
            block = np.zeros((self.shape[0], slots.size) + self.shape[1:])
            self._slots = (slots, block, diag.index)
            self.diag.update({name: block[:, s] for s, name in enumerate(diag.index)})
            _store_slots(block, i, self.idx, diag.array, slots)
            return
        for name, x in diag.items():
            d = self.diag.get(name)
            if d is None:
                d = self.diag[name] = np.zeros(self.shape)
            d[i] = self._rows(x)

    def freeze(self, b: int, drop_last: bool = False) -> None:
        """Scenario b retired: its history ends with the samples stored so far (without
        the last one if ``drop_last``)."""
        self.frozen.setdefault(b, max(self.stored - (1 if drop_last else 0), 0))

    def result(self, b: int, bank: FaultBank, meta: dict, Tc: float, joint_names) -> SimulationResult:
        r = self.pos.get(b)
        count = self.frozen.get(b, self.stored) if r is not None else 0
        n = self.shape[2]
        sl = slice(0, count)
        fidx = [i for i, (bb, _) in enumerate(bank.flat) if bb == b]
        est_keys = set(meta["controller"].get("estimate_keys", ())) or {"k_hat", "d_hat"}

        def take(x):
            return x[sl, r].copy() if r is not None else np.zeros((0,) + x.shape[2:])

        est = {k: take(v) for k, v in self.diag.items() if k in est_keys}
        sliding = {k: take(v) for k, v in self.diag.items() if k not in est_keys}
        arrays = {k: take(v) if v.shape[0] else np.zeros((0, n)) for k, v in self.arrays.items()}
        extra = {"q_meas": arrays.pop("q_meas"), "v_meas": arrays.pop("v_meas"), "tau_sat": arrays.pop("tau_sat")}
        if self.base is not None:
            both = take(self.base)
            extra["base_pose"], extra["base_twist"] = both[..., :7].copy(), both[..., 7:].copy()
        if self.lock is not None:
            extra["lock_torque"] = take(self.lock)
        t = (np.arange(count) * self.every) * Tc          # k · Tc with k = i · record_every
        return SimulationResult(
            t=t, fault_active=self.flags[sl][:, fidx].copy() if r is not None else np.zeros((0, len(fidx)), bool),
            fault_joints=np.array([bank.flat[i][1].joint for i in fidx], dtype=int),
            fault_labels=[bank.flat[i][1].label(joint_names) for i in fidx], estimates=est, sliding=sliding,
            meta=meta, signals=extra, **arrays)
