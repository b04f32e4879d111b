"""Durable campaign results: an append-only JSON-lines log, and the table rebuilt from it.

Layout of a campaign directory::

    .lock             held (fcntl.flock) by the run writing the directory
    campaign.json     identity of the campaign (hash of its normalized description)
    campaign.toml     the campaign file as given (for people; not read back)
    results.jsonl     one JSON object per finished scenario, appended and fsync'ed
    results.csv       the table, one row per scenario sorted by index (rebuilt from the log)
    results.parquet   the same table with typed columns (list-valued axes as lists; with pyarrow)

A scenario counts as done only once its line is on disk (``write`` + ``flush`` +
``os.fsync``), so a crash, a kill or Ctrl-C loses at most the scenarios in flight.  A
line cut short by a crash is dropped (and the file truncated to its last complete line)
when the directory is opened again, and a line cut short by a full disk is cut off at
once (the run then stops with exit 2 and resumes once there is space); a complete line that is not a result (edited by
hand) stops the run with an error naming the line, and nothing is changed.  Rows are
keyed by the scenario key (:meth:`~dsmc_pin.scenarios.Scenario.key`); the first row of a
key wins.  Every other file is written with :func:`dsmc_pin.atomic.atomic_write`.

The tables are built with pandas (a dependency of the package) and written as CSV by
pandas and as Parquet by pyarrow, the ``tables`` extra (``pip install
"dsmc-pin[tables]"``): without pyarrow a campaign writes everything but
``results.parquet`` and says so.  Their column ``wall_time_s`` is the only one that depends on the machine
and the load; :data:`NONDETERMINISTIC_COLUMNS` lists what to drop before comparing two
runs.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from ..atomic import atomic_write, atomic_write_text, check_output_dir
from ..errors import OutputError, ResultFileError, ScenarioError

__all__ = [
    "CAMPAIGN_MARKERS",
    "NONDETERMINISTIC_COLUMNS",
    "OUTCOMES",
    "CampaignChangedError",
    "ResultStore",
    "read_results",
    "read_table",
    "require_pandas",
    "table_frame",
    "table_records",
]

FORMAT_VERSION = 1
#: Columns that differ between two runs of the same campaign (timings).
NONDETERMINISTIC_COLUMNS = ("wall_time_s",)
#: Per-joint metrics that get no ``<name>_max`` column (an estimate or a state, not a cost).
NO_MAX = ("k_hat_final", "k_hat_held", "k_hat_steady_min", "k_hat_steady_max")
#: Keys of a fault's metrics that are already in the row (axes, parameters).
_FAULT_KNOWN = ("joint", "type", "onset", "peak_error", "recovery_time")
#: What a scenario's row can say about its run.
OUTCOMES = ("ok", "diverged", "error")
#: Files that make a folder a campaign's (``dsmc-pin simulate`` refuses such a folder).
CAMPAIGN_MARKERS = ("campaign.json", "results.jsonl")
#: Files of a ``dsmc-pin simulate`` run (a campaign refuses a folder holding them).
SIMULATE_MARKERS = ("result.npz", "metrics.json")
#: The install command of the Parquet table.
PARQUET_HINT = 'pip install "dsmc-pin[tables]"'


class CampaignChangedError(ScenarioError):
    """The output directory holds results of a different campaign."""


def require_pandas():
    """``pandas``, or a clear error with the install command (pandas is a dependency of
    the package: only a broken install lacks it)."""
    try:
        import pandas  # type: ignore[import-untyped, unused-ignore]
    except ImportError as exc:
        raise OutputError(f"campaign tables need pandas ({exc}), a dependency of dsmc-pin; reinstall it with "
                          "`pip install dsmc-pin` or `pip install pandas`") from None
    return pandas


def have_pyarrow() -> bool:
    """Whether ``results.parquet`` can be written (pyarrow, the ``tables`` extra)."""
    try:
        import pyarrow  # type: ignore[import-untyped, unused-ignore]  # noqa: F401
        import pyarrow.parquet  # type: ignore[import-untyped, unused-ignore]  # noqa: F401
    except ImportError:
        return False
    return True


def _json_default(x):
    if hasattr(x, "item"):
        return x.item()
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _json(v: Any) -> str:
    return json.dumps(v, sort_keys=True, separators=(",", ":"), default=_json_default)


class ResultStore:
    """The campaign directory ``out_dir`` (created if needed; refused with an
    :class:`~dsmc_pin.errors.OutputError` if it cannot be a folder we write)."""

    #: Everything a campaign run writes; ``--restart`` removes exactly these.
    OUTPUTS = ("campaign.json", "campaign.toml", "results.jsonl", "results.csv", "results.parquet", "summary.txt",
               "plots", "worst", "trajectories")

    def __init__(self, out_dir: str | os.PathLike):
        self._given = out_dir          # checked as given: Path("") would be the current folder
        self.dir = Path(out_dir)
        self.log_path = self.dir / "results.jsonl"
        self.meta_path = self.dir / "campaign.json"
        self.csv_path = self.dir / "results.csv"
        self.parquet_path = self.dir / "results.parquet"
        self._fd: int | None = None          # results.jsonl, opened O_APPEND (unbuffered: see append)
        self._lock: TextIO | None = None

    # ------------------------------------------------------------------ the lock
    def lock(self) -> None:
        """Check the folder and take its lock (``fcntl.flock`` on ``.lock``).

        Two runs on one folder would both run every scenario and interleave their
        lines; the second is refused with an :class:`OutputError` naming the folder.
        The lock goes with the process (a killed run leaves no stale lock).  On
        systems without ``fcntl`` (Windows) the folder is not locked.
        """
        check_output_dir(self._given, "--out")
        self._refuse_a_run_folder()
        try:
            import fcntl
        except ImportError:   # pragma: no cover - Windows
            return
        path = self.dir / ".lock"
        try:
            fh = open(path, "a+", encoding="utf-8")  # noqa: SIM115 - held open: the lock lives with it
        except OSError as exc:
            raise OutputError(f"cannot create {str(path)!r}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise OutputError(f"--out {str(self.dir)!r} is in use by another campaign run ({holder}); wait for it "
                              "to finish or choose another --out") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        self._lock = fh

    def _refuse_a_run_folder(self) -> None:
        """A ``dsmc-pin simulate`` folder is not a campaign's: its plots/ would be mixed
        with (or, with --restart, deleted for) the campaign's."""
        found = [name for name in SIMULATE_MARKERS if (self.dir / name).exists()]
        if found:
            raise OutputError(f"--out {str(self.dir)!r} holds the run of `dsmc-pin simulate` ({', '.join(found)}); a "
                              f"campaign writes {', '.join(self.OUTPUTS[:3])}, results.csv, summary.txt and plots/ "
                              "there: choose another --out")

    def unlock(self) -> None:
        if self._lock is not None:
            self._lock.close()    # closing the file releases the flock
            self._lock = None

    # ------------------------------------------------------------------ opening
    def prepare(self, campaign, *, restart: bool = False, source_text: str | None = None) -> dict[str, dict]:
        """Lock the folder, check (or record) the campaign's identity; return the
        finished rows by key."""
        if self._lock is None:
            self.lock()
        if restart:
            for name in self.OUTPUTS:
                p = self.dir / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        identity, digest = campaign.identity(), campaign.identity_hash()
        if self.meta_path.exists():
            try:
                stored = json.loads(self.meta_path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise CampaignChangedError(f"{self.meta_path} is unreadable ({exc}); use --restart to start over "
                                           "or choose another --out") from None
            if not isinstance(stored, dict) or stored.get("identity_hash") != digest:
                old = stored.get("identity", {}) if isinstance(stored, dict) else {}
                changed = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
                urdf = ""
                if "urdf" in changed and isinstance(old.get("urdf"), dict):
                    files = sorted(f for f in set(old["urdf"]) | set(identity["urdf"])
                                   if old["urdf"].get(f) != identity["urdf"].get(f))
                    urdf = f" (URDF files changed: {', '.join(files)})"
                raise CampaignChangedError(
                    f"{self.dir} holds results of a different campaign: it was started from a campaign hashing to "
                    f"{stored.get('identity_hash') if isinstance(stored, dict) else '?'}, this one hashes to "
                    f"{digest} (changed: {', '.join(changed)}){urdf}. Re-run with --restart to discard those results "
                    f"(restart=True in Python), or choose another --out directory.")
        elif self.log_path.exists() and self.log_path.stat().st_size > 0:
            raise CampaignChangedError(f"{self.log_path} exists but {self.meta_path.name} does not: cannot tell "
                                       "which campaign it belongs to; use --restart or another --out")
        else:
            meta = {"format": FORMAT_VERSION, "identity_hash": digest, "name": campaign.name,
                    "scenarios": campaign.count, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    "identity": identity}
            atomic_write_text(self.meta_path, json.dumps(meta, indent=1, sort_keys=True, default=_json_default))
            if source_text is not None:
                atomic_write_text(self.dir / "campaign.toml", source_text)
        done = read_results(self.dir, repair=True)
        self._open_log()
        return done

    def _open_log(self) -> int:
        if self._fd is None:
            try:
                self._fd = os.open(self.log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
            except OSError as exc:
                raise OutputError(f"cannot write {str(self.log_path)!r}: {exc.strerror or exc}") from None
        return self._fd

    # ------------------------------------------------------------------ writing
    def append(self, rows: Sequence[Mapping]) -> None:
        """Append rows and make them durable (``os.write`` then ``os.fsync``) before returning.

        The log is written with ``os.write`` on an ``O_APPEND`` descriptor, not through a
        buffered file: a write that fails (a full disk) leaves no bytes in a buffer to be
        flushed again at close.  A write that got only part of the rows onto the disk
        is cut back to the log's previous end, so the log ends with its last complete
        line; then :class:`OutputError` (exit 2) names the file and the cause.
        """
        if not rows:
            return
        data = "".join(json.dumps(r, sort_keys=True, separators=(",", ":"), default=_json_default,
                                  allow_nan=True) + "\n" for r in rows).encode("utf-8")
        fd = self._open_log()
        try:
            end = os.fstat(fd).st_size
        except OSError as exc:
            raise OutputError(f"cannot append to {str(self.log_path)!r}: {exc.strerror or exc}") from None
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        except OSError as exc:
            # If this fails too, read_results(repair=True) drops the torn last line when the
            # folder is opened again.
            with contextlib.suppress(OSError):
                os.ftruncate(fd, end)
            raise OutputError(f"cannot append to {str(self.log_path)!r}: {exc.strerror or exc}") from None
        try:
            os.fsync(fd)
        except OSError as exc:
            raise OutputError(f"cannot append to {str(self.log_path)!r}: {exc.strerror or exc}") from None

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                os.close(fd)
            except OSError:
                pass       # nothing is buffered: every row was written and fsync'ed by append()

    def write_table(self, campaign, planned, done: Mapping[str, Mapping]) -> Path:
        """Write ``results.csv`` and, with pyarrow, ``results.parquet`` (the finished
        scenarios, sorted by index), each atomically; returns the CSV's path.  Without
        pyarrow an older ``results.parquet`` is removed (it would disagree with the CSV)."""
        df = table_frame(campaign, planned, done)
        text_cols = {c: df[c].map(lambda v: v if v is None or isinstance(v, str) else _json(v))
                     for c in df.columns if df[c].dtype == object and c not in ("key", "outcome", "message")}
        csv_text = df.assign(**text_cols).to_csv(index=False, lineterminator="\n")
        atomic_write_text(self.csv_path, csv_text)
        if not have_pyarrow():
            try:
                self.parquet_path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                raise OutputError(f"cannot remove the outdated {str(self.parquet_path)!r}: "
                                  f"{exc.strerror or exc}") from None
            return self.csv_path
        table = _arrow_table(df)
        import pyarrow.parquet as pq  # type: ignore[import-untyped, unused-ignore]

        atomic_write(self.parquet_path, lambda fh: pq.write_table(table, fh))
        return self.csv_path


def _check_row(row: Any) -> str | None:
    """What is wrong with a result row, or None."""
    if not isinstance(row, dict):
        return f"is a JSON {type(row).__name__}, not an object"
    if not isinstance(row.get("key"), str) or not row["key"]:
        return "has no scenario 'key' (a string)"
    if row.get("outcome") not in OUTCOMES:
        return f"has no valid 'outcome' (one of {list(OUTCOMES)}), got {row.get('outcome')!r}"
    return None


def read_results(out_dir: str | os.PathLike, repair: bool = False) -> dict[str, dict]:
    """The rows of ``out_dir/results.jsonl`` by scenario key (first row of a key wins).

    A last line without its newline (a crash while writing) is ignored, and with
    ``repair`` the file is truncated to its last complete line so appends stay valid.
    A complete line that is not valid JSON or lacks ``key`` or ``outcome`` raises
    :class:`~dsmc_pin.errors.ResultFileError` naming the file and line; the file is
    left as it is.
    """
    path = Path(out_dir) / "results.jsonl"
    if not path.exists():
        return {}
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ResultFileError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    cut = data.rfind(b"\n") + 1
    out: dict[str, dict] = {}
    for lineno, line in enumerate(data[:cut].split(b"\n")[:-1], start=1):
        if not line.strip():
            continue
        problem: str | None
        try:
            row = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            problem = f"is not valid JSON ({exc})"
        else:
            problem = _check_row(row)
        if problem is not None:
            raise ResultFileError(f"{path}: line {lineno} {problem}. It was not written by dsmc-pin: repair or "
                                  "delete that line (every other line is kept and resumed), or start over with "
                                  "--restart")
        out.setdefault(row["key"], row)
    if cut < len(data) and repair:
        try:
            with open(path, "r+b") as fh:
                fh.truncate(cut)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise OutputError(f"cannot repair {str(path)!r}: {exc.strerror or exc}") from None
    return out


# ---------------------------------------------------------------------------- the table
def _fault_columns(row: Mapping, fault_index: int | None) -> dict:
    """The varied fault's metrics: peak error, recovery time, recovered, then every other
    scalar the metrics give (``fault_joint_name``, ``fault_recovery_time_relative`` ...)."""
    m = row.get("metrics") or {}
    faults = m.get("faults") or []
    if fault_index is None or fault_index >= len(faults):
        return {}
    fault = faults[fault_index]
    out = {"fault_peak_error": fault.get("peak_error"), "fault_recovery_time": fault.get("recovery_time"),
           "fault_recovered": None if fault.get("peak_error") is None else fault.get("recovery_time") is not None}
    out.update({f"fault_{k}": v for k, v in fault.items()
                if k not in _FAULT_KNOWN and (v is None or isinstance(v, (int, float, str)))})
    return out


def _joint_columns(metrics: Mapping, joint_names: Sequence[str]) -> dict:
    """Every per-joint metric (a list with one value per joint) as ``<name>_<joint name>``
    columns, and ``<name>_max`` (max over joints; not for :data:`NO_MAX`)."""
    out: dict[str, Any] = {}
    for name, vals in metrics.items():
        if not isinstance(vals, list) or len(vals) != len(joint_names) or \
                not all(v is None or isinstance(v, (int, float)) for v in vals):
            continue
        nums = [float("nan") if v is None else float(v) for v in vals]
        if name not in NO_MAX:
            present = [v for v in nums if v == v]
            out[f"{name}_max"] = max(present) if present else None
        out.update({f"{name}_{j}": v for j, v in zip(joint_names, nums, strict=True)})
    return out


def succeeded(row: Mapping, planned) -> bool:
    """Whether the scenario ``planned`` of ``row`` succeeded: the one strict rule of
    :mod:`dsmc_pin.verdict` (not diverged, no healthy joint abandoned, every joint still
    meant to be controlled within ``metrics.threshold`` over the final window)."""
    from ..verdict import judge_row

    return judge_row(row, planned.scenario).success


def _series(pd, values: list, dtype_hint: Any = None):
    """A column with the narrowest honest dtype: nullable integers, booleans, floats,
    strings, or objects (lists, tables, mixed values)."""
    present = [v for v in values if v is not None]
    if dtype_hint is not None:
        return pd.Series(values, dtype=dtype_hint)
    if present and all(isinstance(v, bool) for v in present):
        return pd.Series(values, dtype="boolean")
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pd.Series(values, dtype="Int64")
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pd.Series([float("nan") if v is None else float(v) for v in values], dtype="float64")
    return pd.Series(values, dtype=object)


def table_frame(campaign, planned, done: Mapping[str, Mapping]):
    """The table as a :class:`pandas.DataFrame`: finished scenarios only, sorted by index.

    Columns: ``index, key, seed``, one per axis (``fault.type``, ``fault.factor``,
    ``disturbance.scale`` ...; missing where a fault key does not apply to the row's
    type), ``outcome`` (ok / diverged / error), ``message``, ``success`` and the verdict's other
    columns (:data:`dsmc_pin.verdict.VERDICT_COLUMNS`, see :func:`succeeded`), the varied fault's
    ``fault_peak_error`` (rad), ``fault_recovery_time`` (s; missing: never recovered),
    ``fault_recovered`` and its other metrics ``fault_<key>``; for every per-joint
    metric the maximum over joints ``<metric>_max`` and one column per joint
    ``<metric>_<joint>``, named by the URDF joint name (``rms_error_joint2``); then
    ``diverged_time`` (s), ``steps``, and ``wall_time_s`` (not deterministic).
    """
    pd = require_pandas()
    finished = [(p, done[p.key]) for p in sorted(planned, key=lambda p: p.index) if p.key in done]
    has_fault = campaign.fault is not None or any(p.fault_index is not None for p in planned)
    metrics = [r.get("metrics") or {} for _, r in finished]
    cols: dict[str, Any] = {
        "index": _series(pd, [p.index for p, _ in finished], "Int64"),
        "key": _series(pd, [p.key for p, _ in finished], object),
        "seed": _series(pd, [p.seed for p, _ in finished], "Int64"),
    }
    for c in campaign.columns:
        cols[c] = _series(pd, [p.params.get(c) for p, _ in finished])
    cols["outcome"] = _series(pd, [r.get("outcome") for _, r in finished], object)
    cols["message"] = _series(pd, [r.get("message") or "" for _, r in finished], object)
    from ..verdict import VERDICT_DTYPES, judge_row  # success and what it rests on (dsmc_pin.verdict)

    cols.update(_columns(pd, [judge_row(r, p.scenario).columns() for p, r in finished], VERDICT_DTYPES))
    if has_fault:
        fixed = {"fault_peak_error": "float64", "fault_recovery_time": "float64", "fault_recovered": "boolean"}
        cols.update(_columns(pd, [_fault_columns(r, p.fault_index) for p, r in finished], fixed))
    # A person reads the table: joints by their URDF names (the arm of each row's scenario).
    per_joint = [_joint_columns(m, p.scenario.plant().joint_names) for (p, _), m in zip(finished, metrics, strict=True)]
    cols.update(_columns(pd, per_joint))
    cols["diverged_time"] = _series(pd, [m.get("diverged_time") for m in metrics], "float64")
    cols["steps"] = _series(pd, [m.get("steps") for m in metrics], "Int64")
    cols["wall_time_s"] = _series(pd, [r.get("wall_time_s") for _, r in finished], "float64")
    return pd.DataFrame(cols, index=pd.RangeIndex(len(finished)))


def _columns(pd, rows: list[dict], dtypes: Mapping[str, Any] | None = None) -> dict:
    """Columns (in order of first appearance) of per-row dicts; a row without a key is
    missing there.  ``dtypes`` fixes the columns it names (also when no row has them)."""
    dtypes = dtypes or {}
    names = list(dict.fromkeys([*dtypes, *(k for r in rows for k in r)]))
    return {c: _series(pd, [r.get(c) for r in rows], dtypes.get(c)) for c in names}


def table_records(campaign, planned, done: Mapping[str, Mapping]) -> list[dict]:
    """The rows of :func:`table_frame` as dicts of plain Python values (missing: None)."""
    df = table_frame(campaign, planned, done)
    rows = df.astype(object).where(df.notna(), None).to_dict("records")
    return [{k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()} for r in rows]


def _arrow_table(df):
    """A pyarrow table of ``df``: list-valued columns as Arrow lists; a column pyarrow
    cannot type (tables, mixed kinds) as JSON text."""
    import pyarrow as pa  # type: ignore[import-untyped, unused-ignore]

    arrays, names = [], []
    for c in df.columns:
        s = df[c]
        if s.dtype == object and c not in ("key", "outcome", "message"):
            values = [None if v is None else v for v in s.tolist()]
            try:
                arr = pa.array(values)
                if pa.types.is_struct(arr.type):
                    raise TypeError("tables are written as JSON text")
            except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError):
                arr = pa.array([None if v is None else (v if isinstance(v, str) else _json(v)) for v in values],
                               type=pa.string())
        else:
            arr = pa.Array.from_pandas(s)
        arrays.append(arr)
        names.append(str(c))
    return pa.Table.from_arrays(arrays, names=names)


def read_table(path: str | os.PathLike) -> list[dict[str, str]]:
    """``results.csv`` as a list of {column: text} (the standard library's CSV reader;
    ``pandas.read_csv`` or ``pandas.read_parquet`` give typed columns)."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def deterministic_view(rows: Iterable[Mapping[str, str]]) -> list[dict[str, str]]:
    """Rows without :data:`NONDETERMINISTIC_COLUMNS`, for comparing two runs."""
    return [{k: v for k, v in r.items() if k not in NONDETERMINISTIC_COLUMNS} for r in rows]
