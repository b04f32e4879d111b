"""A finished simulation: raw arrays plus named accessors, saved as a plain ``.npz``.

The file is readable with numpy alone (``np.load(path)``; no pickles): every array
under its own key, estimates as ``est_<name>``, sliding variables as ``sl_<name>``,
fault labels as strings, and ``meta`` a JSON string (arm source, joint names,
controller and gains, scenario, time steps, outcome, metrics).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ResultFileError

__all__ = ["SimulationResult", "load_result"]

_ARRAYS = ("t", "q", "v", "q_ref", "v_ref", "tau_cmd", "tau_applied", "disturbance")
FORMAT_VERSION = 1


@dataclass
class SimulationResult:
    """Time histories of one scenario, sampled every ``meta['record_every']`` control periods.

    Attributes (T samples, n joints, F faults)
    ----------
    t : (T,) s.   q, v : (T, n) true plant state, rad and rad/s.
    q_ref, v_ref : (T, n) reference.   tau_cmd : (T, n) controller output u, N·m.
    tau_applied : (T, n) what the faulty actuators deliver, u_f, N·m.
    disturbance : (T, n) u_d, N·m.
    fault_active : (T, F) bool.   fault_joints : (F,) int.   fault_labels : list of F str.
    estimates : name -> (T, n) (``k_hat``, ``d_hat``).   sliding : name -> (T, n) (``s``, ``sigma``, ``z``).
    meta : dict (see module doc); ``meta['metrics']`` holds the run's metrics.
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    q_ref: np.ndarray
    v_ref: np.ndarray
    tau_cmd: np.ndarray
    tau_applied: np.ndarray
    disturbance: np.ndarray
    fault_active: np.ndarray
    fault_joints: np.ndarray
    fault_labels: list[str]
    estimates: dict[str, np.ndarray] = field(default_factory=dict)
    sliding: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    # ---------------------------------------------------------------- accessors
    @property
    def n(self) -> int:
        return self.q.shape[1]

    @property
    def error(self) -> np.ndarray:
        """e = q − q_d, (T, n) rad."""
        return self.q - self.q_ref

    @property
    def metrics(self) -> dict:
        return self.meta.get("metrics", {})

    @property
    def diverged(self) -> bool:
        return bool(self.meta.get("diverged", False))

    @property
    def joint_names(self) -> list[str]:
        return list(self.meta.get("joint_names", [f"joint{i + 1}" for i in range(self.n)]))

    def fault_onsets(self) -> list[tuple[int, float, str]]:
        """(joint, onset s, label) of every fault, for plots and viewers."""
        return [(int(f["joint"]), float(f["onset"]), lab)
                for f, lab in zip(self.meta.get("faults", []), self.fault_labels)]

    def plot(self, out_dir=None, **kwargs):
        """Figures of this result (delegates to :mod:`dsmc_pin.plotting`)."""
        from . import plotting

        return plotting.plot_result(self, out_dir=out_dir, **kwargs)

    # ---------------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> Path:
        """Write a compressed ``.npz`` atomically (temp file, then rename)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        arrays["fault_active"] = self.fault_active.astype(bool)
        arrays["fault_joints"] = np.asarray(self.fault_joints, dtype=np.int64)
        arrays["fault_labels"] = np.array(self.fault_labels, dtype=str)
        for k, a in self.estimates.items():
            arrays[f"est_{k}"] = a
        for k, a in self.sliding.items():
            arrays[f"sl_{k}"] = a
        meta = dict(self.meta, format_version=FORMAT_VERSION)
        arrays["meta"] = np.array(json.dumps(meta, default=_json_default))
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SimulationResult":
        return load_result(path)


def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def load_result(path: str | os.PathLike) -> SimulationResult:
    """Read a result file, checking it is complete, consistent and finite.

    Raises :class:`ResultFileError` naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise ResultFileError(f"result file not found: {str(path)!r}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ResultFileError(f"{path.name} is not a readable result file (truncated or corrupt?): {exc}") from None
    missing = [k for k in (*_ARRAYS, "fault_active", "fault_joints", "fault_labels", "meta") if k not in data]
    if missing:
        raise ResultFileError(f"{path.name} lacks the arrays {missing}; is it a dsmc-pin result?")
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError as exc:
        raise ResultFileError(f"{path.name}: metadata is not valid JSON: {exc}") from None
    T = data["t"].shape[0]
    n = data["q"].shape[1] if data["q"].ndim == 2 else -1
    for k in _ARRAYS[1:]:
        if data[k].shape != (T, n):
            raise ResultFileError(f"{path.name}: array {k!r} has shape {data[k].shape}, expected {(T, n)}")
    if data["fault_active"].shape[0] != T:
        raise ResultFileError(f"{path.name}: fault_active has {data['fault_active'].shape[0]} samples, expected {T}")
    est = {k[4:]: v for k, v in data.items() if k.startswith("est_")}
    sl = {k[3:]: v for k, v in data.items() if k.startswith("sl_")}
    for k, a in list(est.items()) + list(sl.items()):
        if a.shape != (T, n):
            raise ResultFileError(f"{path.name}: array {k!r} has shape {a.shape}, expected {(T, n)}")
    for k in _ARRAYS:
        if not np.all(np.isfinite(data[k])):
            bad = int(np.argmax(~np.isfinite(data[k]).reshape(T, -1).all(axis=1))) if data[k].ndim > 1 else 0
            raise ResultFileError(f"{path.name}: array {k!r} holds non-finite values (first at sample {bad})")
    if "joint_names" in meta and len(meta["joint_names"]) != n:
        raise ResultFileError(f"{path.name}: {len(meta['joint_names'])} joint names for {n} joints")
    return SimulationResult(
        t=data["t"], q=data["q"], v=data["v"], q_ref=data["q_ref"], v_ref=data["v_ref"],
        tau_cmd=data["tau_cmd"], tau_applied=data["tau_applied"], disturbance=data["disturbance"],
        fault_active=data["fault_active"].astype(bool), fault_joints=data["fault_joints"],
        fault_labels=[str(s) for s in data["fault_labels"]], estimates=est, sliding=sl, meta=meta)
