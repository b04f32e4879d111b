"""A finished simulation: raw arrays plus named accessors, saved as a plain ``.npz``.

The file is readable with numpy alone (``np.load(path)``; no pickles): every array
under its own key, estimates as ``est_<name>``, sliding variables as ``sl_<name>``,
fault labels as strings, and ``meta`` a JSON string (arm source, joint names,
controller and gains, scenario, time steps, outcome, metrics).
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_write, atomic_write_text
from .errors import OutputError, ResultFileError

__all__ = ["SimulationResult", "load_result", "json_safe", "metrics_json", "write_metrics_json"]

_ARRAYS = ("t", "q", "v", "q_ref", "v_ref", "tau_cmd", "tau_applied", "disturbance")
FORMAT_VERSION = 1
#: The zlib level of a result file's members when it is compressed (``save(...,
#: compress=True)``): 1, the fastest deflate (numpy's default is 6).  Float histories
#: hardly compress: level 6 takes about twice as long for a file only slightly smaller.
#: By default the members are stored, not deflated: the paper run's file is 13.2 MB
#: instead of 9.0 and is written in 0.013 s instead of 0.284 s (``scripts/benchmark.py``
#: section (b) times both), which was a quarter of ``dsmc-pin simulate``'s whole process.
NPZ_LEVEL = 1


def _write_npz(fh, arrays: dict[str, np.ndarray], compress: bool = False) -> None:
    """The file :func:`numpy.savez` writes (a zip64 archive of stored ``<key>.npy``
    members, no pickles) or, with ``compress``, the one :func:`numpy.savez_compressed`
    writes, at zlib level :data:`NPZ_LEVEL`."""
    kind = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(fh, mode="w", compression=kind, compresslevel=NPZ_LEVEL if compress else None,
                         allowZip64=True) as zf:
        for key, a in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(a), allow_pickle=False)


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
    #: Further per-sample signals: ``q_meas``, ``v_meas`` (what the sensors output),
    #: ``tau_sat`` (the command after saturation and rate limit), ``lock_torque`` (the
    #: reaction of locked joints), and for a free-floating base ``base_pose`` (T, 7:
    #: position, quaternion x y z w) and ``base_twist`` (T, 6: Pinocchio's local frame).
    #: Saved as ``sig_<name>``.
    signals: dict[str, np.ndarray] = field(default_factory=dict)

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
                for f, lab in zip(self.meta.get("faults", []), self.fault_labels, strict=False)]

    def plot(self, out_dir: str | os.PathLike | None = None, *, prefix: str = "",
             show_sliding: bool = True) -> dict[str, Any]:
        """Figures of this result (delegates to :func:`dsmc_pin.plotting.plot_result`).

        With ``out_dir``: PNG files written there atomically, returns {name: path};
        without: returns {name: matplotlib Figure}.
        """
        from . import plotting

        return plotting.plot_result(self, out_dir=out_dir, prefix=prefix, show_sliding=show_sliding)

    # ---------------------------------------------------------------- files
    def save(self, path: str | os.PathLike, compress: bool = False) -> Path:
        """Write a ``.npz`` atomically (:func:`dsmc_pin.atomic.atomic_write`: a uniquely
        named temporary file, fsync, rename), so concurrent writers never mix; each
        member carries its CRC-32, so a corrupt file is told on loading.  ``compress``:
        deflate the members (about 30 % smaller, several times slower to write:
        :data:`NPZ_LEVEL`).

        Raises :class:`~dsmc_pin.errors.OutputError` if the file cannot be written.
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        arrays["fault_active"] = self.fault_active.astype(bool)
        arrays["fault_joints"] = np.asarray(self.fault_joints, dtype=np.int64)
        arrays["fault_labels"] = np.array(self.fault_labels, dtype=str)
        for k, a in self.estimates.items():
            arrays[f"est_{k}"] = a
        for k, a in self.sliding.items():
            arrays[f"sl_{k}"] = a
        for k, a in self.signals.items():
            arrays[f"sig_{k}"] = a
        meta = dict(self.meta, format_version=FORMAT_VERSION)
        arrays["meta"] = np.array(json.dumps(json_safe(meta), allow_nan=False))
        for k, a in arrays.items():
            if np.asanyarray(a).dtype.hasobject:
                raise OutputError(f"cannot write {path}: the array {k!r} holds Python objects (dtype object); a "
                                  "result file holds numbers, booleans and strings only (no pickles)")
        return atomic_write(path, lambda fh: _write_npz(fh, arrays, compress))

    def to_pandas(self) -> Any:
        """The time histories as a :class:`pandas.DataFrame` indexed by ``t`` (s).

        Columns are a two-level index (quantity, joint name): ``q``, ``v``, ``q_ref``,
        ``v_ref``, ``error`` (rad, rad/s), ``tau_cmd``, ``tau_applied``, ``disturbance``
        (N·m), each estimate and sliding variable by its name, and ``fault_active``
        (bool) by fault label.  ``df["q"]["joint2"]`` is joint2's angle; write Parquet
        with ``df.to_parquet(path)`` (pyarrow).  Needs pandas (``pip install
        "dsmc-pin[tables]"``).
        """
        try:
            import pandas as pd
        except ImportError as exc:
            raise ImportError(f"SimulationResult.to_pandas needs pandas ({exc}); install it with "
                              "`pip install \"dsmc-pin[tables]\"`") from None
        names = self.joint_names
        blocks = {k: getattr(self, k) for k in ("q", "v", "q_ref", "v_ref")}
        blocks["error"] = self.error
        blocks.update({k: getattr(self, k) for k in ("tau_cmd", "tau_applied", "disturbance")})
        blocks.update(self.estimates)
        blocks.update(self.sliding)
        cols, data = [], []
        for k, a in blocks.items():
            for i, name in enumerate(names):
                cols.append((k, name))
                data.append(np.asarray(a)[:, i])
        frame = pd.DataFrame(dict(zip(range(len(cols)), data, strict=True)),
                             index=pd.Index(np.asarray(self.t), name="t"))
        frame.columns = pd.MultiIndex.from_tuples(cols, names=["quantity", "joint"])
        if len(self.fault_labels):
            fa = pd.DataFrame(np.asarray(self.fault_active, dtype=bool), index=frame.index,
                              columns=pd.MultiIndex.from_tuples([("fault_active", lab) for lab in self.fault_labels],
                                                                names=["quantity", "joint"]))
            frame = pd.concat([frame, fa], axis=1)
        return frame

    @classmethod
    def load(cls, path: str | os.PathLike) -> SimulationResult:
        return load_result(path)


def json_safe(x):
    """``x`` with numpy scalars and arrays as Python values and NaN / ±inf as None.

    JSON has no NaN: ``json.dumps`` would write the invalid token ``NaN``.  A metric
    or diagnostic that is not a finite number is written as ``null`` instead.
    """
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def metrics_json(metrics: dict, joint_names=None) -> str:
    """``metrics.json`` text: valid JSON (non-finite numbers as null), and every fault
    with ``joint`` (0-based index) and ``joint_name`` (its URDF joint name)."""
    m = json_safe(metrics)
    if joint_names is not None:
        for f in m.get("faults", []):
            j = f.get("joint")
            if isinstance(j, int) and 0 <= j < len(joint_names):
                f["joint_name"] = str(joint_names[j])
    return json.dumps(m, indent=2, allow_nan=False) + "\n"


def write_metrics_json(path: str | os.PathLike, metrics: dict, joint_names=None) -> Path:
    """Write :func:`metrics_json` to ``path`` atomically."""
    return atomic_write_text(path, metrics_json(metrics, joint_names))


def load_result(path: str | os.PathLike) -> SimulationResult:
    """Read a result file, checking it is complete, consistent and finite.

    Raises :class:`ResultFileError` naming the file and the problem.
    """
    path = Path(path)
    data = _read_npz(path)
    meta = _read_meta(path, data)
    est, sl, sig = _check_arrays(path, data, meta)
    return SimulationResult(
        t=data["t"], q=data["q"], v=data["v"], q_ref=data["q_ref"], v_ref=data["v_ref"],
        tau_cmd=data["tau_cmd"], tau_applied=data["tau_applied"], disturbance=data["disturbance"],
        fault_active=data["fault_active"].astype(bool), fault_joints=data["fault_joints"],
        fault_labels=[str(s) for s in data["fault_labels"]], estimates=est, sliding=sl, meta=meta, signals=sig)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of the result file ``path``: a readable .npz holding every required array."""
    from .paths import check_input_file

    check_input_file(path, "result file", ResultFileError, "a result.npz written by `dsmc-pin simulate`")
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise ResultFileError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    if not head.startswith(b"PK"):
        looks = " (it looks like JSON: metrics.json? give the result.npz beside it)" \
            if head.lstrip()[:1] in (b"{", b"[") else ""
        raise ResultFileError(f"{path.name} is not a dsmc-pin result file (a .npz written by `dsmc-pin "
                              f"simulate` or SimulationResult.save){looks}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError, RuntimeError) as exc:
        raise ResultFileError(f"{path.name} is not a readable result file (truncated or corrupt?): "
                              f"{type(exc).__name__}: {exc}") from None
    missing = [k for k in (*_ARRAYS, "fault_active", "fault_joints", "fault_labels", "meta") if k not in data]
    if missing:
        raise ResultFileError(f"{path.name} lacks the arrays {missing}; is it a dsmc-pin result?")
    return data


def _read_meta(path: Path, data: dict[str, np.ndarray]) -> dict:
    """The JSON metadata object stored in ``data['meta']``."""
    try:
        meta = json.loads(str(data["meta"]))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ResultFileError(f"{path.name}: metadata is not valid JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise ResultFileError(f"{path.name}: metadata is not a JSON object")
    return meta


def _check_arrays(path: Path, data: dict[str, np.ndarray], meta: dict
                  ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Check the shapes and finiteness of the arrays; return the estimates, sliding variables
    and further signals (``est_*``, ``sl_*``, ``sig_*``) by name."""
    if data["t"].ndim != 1 or data["q"].ndim != 2:
        raise ResultFileError(f"{path.name}: t has shape {data['t'].shape} and q {data['q'].shape}; "
                              "expected (T,) and (T, n)")
    T = data["t"].shape[0]
    n = data["q"].shape[1] if data["q"].ndim == 2 else -1
    for k in _ARRAYS[1:]:
        if data[k].shape != (T, n):
            raise ResultFileError(f"{path.name}: array {k!r} has shape {data[k].shape}, expected {(T, n)}")
    if data["fault_active"].shape[0] != T:
        raise ResultFileError(f"{path.name}: fault_active has {data['fault_active'].shape[0]} samples, expected {T}")
    est = {k[4:]: v for k, v in data.items() if k.startswith("est_")}
    sl = {k[3:]: v for k, v in data.items() if k.startswith("sl_")}
    sig = {k[4:]: v for k, v in data.items() if k.startswith("sig_")}
    for k, a in sig.items():
        if a.shape[0] != T:
            raise ResultFileError(f"{path.name}: signal {k!r} has {a.shape[0]} samples, expected {T}")
    for k, a in list(est.items()) + list(sl.items()):
        if a.shape != (T, n):
            raise ResultFileError(f"{path.name}: array {k!r} has shape {a.shape}, expected {(T, n)}")
    for k in _ARRAYS:
        if not np.all(np.isfinite(data[k])):
            bad = int(np.argmax(~np.isfinite(data[k]).reshape(T, -1).all(axis=1))) if data[k].ndim > 1 else 0
            raise ResultFileError(f"{path.name}: array {k!r} holds non-finite values (first at sample {bad})")
    if "joint_names" in meta and len(meta["joint_names"]) != n:
        raise ResultFileError(f"{path.name}: {len(meta['joint_names'])} joint names for {n} joints")
    return est, sl, sig
