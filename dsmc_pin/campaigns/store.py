"""Durable campaign results: an append-only JSON-lines log, and the table rebuilt from it.

Layout of a campaign directory::

    campaign.json     identity of the campaign (hash of its normalized description)
    campaign.toml     the campaign file as given (for people; not read back)
    results.jsonl     one JSON object per finished scenario, appended and fsync'ed
    results.csv       the table, one row per scenario sorted by index (rebuilt from the log)

A scenario counts as done only once its line is on disk (``write`` + ``flush`` +
``os.fsync``), so a crash, a kill or Ctrl-C loses at most the scenarios in flight.  A
line cut short by a crash is dropped (and the file truncated to its last complete line)
when the directory is opened again.  Rows are keyed by the scenario key
(:meth:`~dsmc_pin.scenarios.Scenario.key`); the first row of a key wins.

``results.csv`` needs nothing but a CSV reader (``pandas.read_csv`` works): empty cells
are missing values, tables and arrays are JSON text.  Its column ``wall_time_s`` is the
only one that depends on the machine and the load; :data:`NONDETERMINISTIC_COLUMNS`
lists what to drop before comparing two runs.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from ..errors import ScenarioError

__all__ = ["ResultStore", "CampaignChangedError", "table_rows", "read_results", "read_table",
           "NONDETERMINISTIC_COLUMNS", "PER_JOINT_METRICS"]

FORMAT_VERSION = 1
#: Columns that differ between two runs of the same campaign (timings).
NONDETERMINISTIC_COLUMNS = ("wall_time_s",)
#: Per-joint metrics, written as ``<name>_<joint>`` columns (and ``<name>_max``).
PER_JOINT_METRICS = ("rms_error", "steady_max_error", "max_abs_torque", "torque_total_variation", "k_hat_final")
_MAX_OF = ("rms_error", "steady_max_error", "max_abs_torque", "torque_total_variation")


class CampaignChangedError(ScenarioError):
    """The output directory holds results of a different campaign."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` via a temporary file and a rename (never half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return path


def _json_default(x):
    if hasattr(x, "item"):
        return x.item()
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


class ResultStore:
    """The campaign directory ``out_dir`` (created if needed)."""

    #: Everything a campaign run writes; ``--restart`` removes exactly these.
    OUTPUTS = ("campaign.json", "campaign.toml", "results.jsonl", "results.csv", "summary.txt",
               "plots", "worst", "trajectories")

    def __init__(self, out_dir: str | os.PathLike):
        self.dir = Path(out_dir)
        self.log_path = self.dir / "results.jsonl"
        self.meta_path = self.dir / "campaign.json"
        self.csv_path = self.dir / "results.csv"
        self._fh = None

    # ------------------------------------------------------------------ opening
    def prepare(self, campaign, *, restart: bool = False, source_text: str | None = None) -> dict[str, dict]:
        """Check (or record) the campaign's identity; return the finished rows by key."""
        self.dir.mkdir(parents=True, exist_ok=True)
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
                stored = json.loads(self.meta_path.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise CampaignChangedError(f"{self.meta_path} is unreadable ({exc}); use --restart to start over "
                                           "or choose another --out") from None
            if stored.get("identity_hash") != digest:
                old = stored.get("identity", {})
                changed = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
                raise CampaignChangedError(
                    f"{self.dir} holds results of a different campaign: it was started from a campaign hashing to "
                    f"{stored.get('identity_hash')}, this one hashes to {digest} (changed: {', '.join(changed)}). "
                    f"Re-run with --restart to discard those results (restart=True in Python), or choose another "
                    f"--out directory.")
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
        self._fh = open(self.log_path, "a", encoding="utf-8")
        return done

    # ------------------------------------------------------------------ writing
    def append(self, rows: Sequence[Mapping]) -> None:
        """Append rows and make them durable before returning."""
        if not rows:
            return
        if self._fh is None:
            self._fh = open(self.log_path, "a", encoding="utf-8")
        text = "".join(json.dumps(r, sort_keys=True, separators=(",", ":"), default=_json_default,
                                  allow_nan=True) + "\n" for r in rows)
        self._fh.write(text)
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def write_table(self, campaign, planned, done: Mapping[str, Mapping]) -> Path:
        """Write ``results.csv`` (rows of the finished scenarios, sorted by index) atomically."""
        columns, rows = table_rows(campaign, planned, done)
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in columns])
        self.dir.mkdir(parents=True, exist_ok=True)
        return atomic_write_text(self.csv_path, buf.getvalue())


def read_results(out_dir: str | os.PathLike, repair: bool = False) -> dict[str, dict]:
    """The rows of ``out_dir/results.jsonl`` by scenario key (first row of a key wins).

    A last line without its newline (a crash while writing) is ignored, and with
    ``repair`` the file is truncated to its last complete line so appends stay valid.
    """
    path = Path(out_dir) / "results.jsonl"
    if not path.exists():
        return {}
    data = path.read_bytes()
    cut = data.rfind(b"\n") + 1
    if cut < len(data) and repair:
        with open(path, "r+b") as fh:
            fh.truncate(cut)
            fh.flush()
            os.fsync(fh.fileno())
    out: dict[str, dict] = {}
    for line in data[:cut].splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # cannot happen with whole lines; never lose the rest for it
        out.setdefault(row["key"], row)
    return out


# ---------------------------------------------------------------------------- the table
def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "True" if v else "False"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, (int, str)):
        return str(v)
    return json.dumps(v, sort_keys=True, separators=(",", ":"), default=_json_default)


def _metric_columns(row: Mapping, fault_index: int | None) -> dict:
    m = row.get("metrics") or {}
    out: dict[str, Any] = {}
    fault = None
    faults = m.get("faults") or []
    if fault_index is not None and fault_index < len(faults):
        fault = faults[fault_index]
    if fault is not None:
        out["fault_peak_error"] = fault.get("peak_error")
        out["fault_recovery_time"] = fault.get("recovery_time")
        out["fault_recovered"] = None if fault.get("peak_error") is None else fault.get("recovery_time") is not None
    for name in _MAX_OF:
        vals = m.get(name)
        if vals:
            out[f"{name}_max"] = max(vals)
    for name in PER_JOINT_METRICS:
        for j, x in enumerate(m.get(name) or []):
            out[f"{name}_{j}"] = x
    if m:
        out["diverged_time"] = m.get("diverged_time")
        out["steps"] = m.get("steps")
    return out


def table_rows(campaign, planned, done: Mapping[str, Mapping]) -> tuple[list[str], list[dict]]:
    """Columns and rows (dicts) of the table: finished scenarios only, sorted by index.

    Columns: ``index, key, seed``, one per axis (``fault.type``, ``fault.factor``,
    ``disturbance.scale`` ...), ``outcome`` (ok / diverged / error), ``message``, the
    varied fault's ``fault_peak_error`` (rad), ``fault_recovery_time`` (s; empty: never
    recovered), ``fault_recovered``, per-joint maxima ``<metric>_max``, per-joint
    ``<metric>_<j>``, ``diverged_time`` (s), ``steps``, and ``wall_time_s`` (not
    deterministic).
    """
    rows = []
    n_joints = 0
    for p in sorted(planned, key=lambda p: p.index):
        r = done.get(p.key)
        if r is None:
            continue
        row = {"index": p.index, "key": p.key, "seed": p.seed}
        row.update({c: p.params.get(c) for c in campaign.columns})
        row["outcome"] = r.get("outcome")
        row["message"] = r.get("message") or ""
        row.update(_metric_columns(r, p.fault_index))
        row["wall_time_s"] = r.get("wall_time_s")
        n_joints = max(n_joints, len((r.get("metrics") or {}).get("rms_error") or []))
        rows.append(row)
    columns = ["index", "key", "seed", *campaign.columns, "outcome", "message"]
    if campaign.fault is not None or any(p.fault_index is not None for p in planned):
        columns += ["fault_peak_error", "fault_recovery_time", "fault_recovered"]
    columns += [f"{name}_max" for name in _MAX_OF]
    columns += [f"{name}_{j}" for name in PER_JOINT_METRICS for j in range(n_joints)]
    columns += ["diverged_time", "steps", "wall_time_s"]
    return columns, rows


def read_table(path: str | os.PathLike) -> list[dict[str, str]]:
    """``results.csv`` as a list of {column: text} (no pandas needed)."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def deterministic_view(rows: Iterable[Mapping[str, str]]) -> list[dict[str, str]]:
    """Rows without :data:`NONDETERMINISTIC_COLUMNS`, for comparing two runs."""
    return [{k: v for k, v in r.items() if k not in NONDETERMINISTIC_COLUMNS} for r in rows]
