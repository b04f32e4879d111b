"""Campaigns against bad outputs, hand-damaged results, edited URDFs, concurrent runs;
the progress bar; the tables (CSV and Parquet); start-up warnings.

Each campaign here is a few scenarios of at most 1 s at dt = 2 ms (or the smoke
campaign), so the module takes well under a minute.
"""

import hashlib
import io
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import default_sigint

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from dsmc_pin.campaigns import (
    Campaign,
    load_campaign,
    read_results,
    read_table,
    run_campaign,
)
from dsmc_pin.campaigns.runner import make_chunks, make_executor, run_chunk
from dsmc_pin.cli import main
from dsmc_pin.errors import OutputError, ScenarioError
from dsmc_pin.urdf import paper_urdf_path

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "campaigns" / "smoke.toml"

TINY = """
name = "tiny"
seed = 5
[base]
scenario = "paper-fault-free"
duration = 1.0
dt = 0.002
[fault]
type = "loss"
joint = 1
onset = 0.5
factor = [0.2, 0.8]
[run]
chunk_size = 1
"""


def _write(tmp_path, text=TINY, name="tiny.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _run(path, out, *extra):
    return main(["campaign", str(path), "--out", str(out), "--workers", "0", "--no-progress", *extra])


# ---------------------------------------------------------------------------- --out
@pytest.mark.parametrize("make_out, message", [
    (lambda t: t / "afile", "is a file, not a folder"),
    (lambda t: t / "afile" / "below", "lies under"),
    (lambda t: "", "must name a folder"),
    (lambda t: "/proc/dsmc-pin-campaign", "cannot be written"),
], ids=["file", "under-a-file", "empty", "proc"])
def test_bad_out_exits_2_with_a_message(tmp_path, capsys, make_out, message):
    (tmp_path / "afile").write_text("not a folder")
    path = _write(tmp_path)
    assert _run(path, make_out(tmp_path)) == 2
    err = capsys.readouterr().err
    assert err.startswith("dsmc-pin: error: --out") and message in err and "Traceback" not in err, err
    assert "warning" not in err              # refused before anything else is said
    assert (tmp_path / "afile").read_text() == "not a folder"
    assert not list(Path.cwd().glob("results.*"))          # `--out ''` did not write here


@pytest.mark.slow
def test_outputs_are_written_atomically_and_nothing_temporary_is_left(tmp_path):
    out = tmp_path / "out"
    assert _run(_write(tmp_path), out) == 0
    names = {p.name for p in out.rglob("*")}
    assert {"campaign.json", "campaign.toml", "results.jsonl", "results.csv", "results.parquet", "summary.txt",
            "success_rate.png", ".lock"} <= names
    assert not [n for n in names if n.endswith(".tmp")], names


# ---------------------------------------------------------------------------- the lock
def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["DSMC_PIN_THREADS"] = "1"
    return env


@pytest.mark.slow
def test_a_second_campaign_on_the_same_out_is_refused(tmp_path, capsys):
    path = tmp_path / "smoke.toml"     # the smoke scenarios, no plots
    path.write_text(SMOKE.read_text().replace("[output]\n", "[output]\nplots = false\n"))
    out = tmp_path / "shared"
    log = out / "results.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "dsmc_pin.cli", "campaign", str(path), "--out", str(out),
                             "--workers", "1", "--no-progress"], env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=default_sigint)
    try:
        t0 = time.time()
        while not (log.exists() and log.read_bytes().count(b"\n") >= 1):
            assert proc.poll() is None, proc.stderr.read()
            assert time.time() - t0 < 60, "the first campaign wrote nothing"
            time.sleep(0.02)
        assert _run(path, out) == 2            # while the first one runs
        err = capsys.readouterr().err
        assert f"--out {str(out)!r} is in use by another campaign run (pid {proc.pid})" in err, err
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert len(log.read_text().splitlines()) == 16            # every scenario once: nothing ran twice
    assert len(read_table(out / "results.csv")) == 16
    assert _run(path, out) == 0                               # the lock went with the first run
    assert "all 16 scenarios already done" in capsys.readouterr().out


# ---------------------------------------------------------------------------- damaged results
@pytest.mark.parametrize("line, problem", [
    ('{"index": 0, "outcome": "ok"}', "has no scenario 'key'"),
    ('{"index": 0, "key": "0123456789abcdef"}', "has no valid 'outcome'"),
    ('{"key": "0123456789abcdef", "outcome": "fine"}', "has no valid 'outcome'"),
    ('[1, 2, 3]', "is a JSON list, not an object"),
    ('{"key": "0123', "is not valid JSON"),
], ids=["no-key", "no-outcome", "bad-outcome", "not-an-object", "broken-json"])
@pytest.mark.slow
def test_a_hand_damaged_results_line_is_named_and_nothing_is_lost(tmp_path, capsys, line, problem):
    path, out = _write(tmp_path), tmp_path / "out"
    assert _run(path, out) == 0
    log = out / "results.jsonl"
    lines = log.read_text().splitlines()
    damaged = "\n".join([lines[0], line, *lines[1:]]) + "\n"
    log.write_text(damaged)
    capsys.readouterr()
    assert _run(path, out) == 2
    err = capsys.readouterr().err
    assert f"{log}: line 2 {problem}" in err and "--restart" in err and "Traceback" not in err, err
    assert log.read_text() == damaged                     # not truncated, not rewritten
    log.write_text("\n".join(lines) + "\n")               # repaired by hand: resumes, nothing to run
    assert _run(path, out) == 0 and "all 2 scenarios already done" in capsys.readouterr().out


@pytest.mark.slow
def test_a_line_cut_short_by_a_crash_is_still_dropped(tmp_path):
    path, out = _write(tmp_path), tmp_path / "out"
    assert _run(path, out) == 0
    log = out / "results.jsonl"
    full = log.read_bytes()
    first = full[:full.index(b"\n") + 1]
    log.write_bytes(first + b'{"key": "abc", "outc')      # no newline: an interrupted append
    assert len(read_results(out)) == 1
    run = run_campaign(load_campaign(path), out, workers=0, progress=False, summary=False)
    assert run.complete and run.ran == 1 and log.read_bytes().count(b"\n") == 2


# ---------------------------------------------------------------------------- edited URDF
@pytest.mark.slow
def test_an_edited_urdf_changes_the_campaign(tmp_path, capsys):
    urdf = tmp_path / "arm.urdf"
    urdf.write_bytes(paper_urdf_path().read_bytes())
    text = TINY.replace('scenario = "paper-fault-free"',
                        'scenario = "paper-fault-free"\narm = {kind = "urdf", name = "arm.urdf"}')
    path, out = _write(tmp_path, text), tmp_path / "out"
    camp = load_campaign(path)
    assert camp.urdf_digests() == {"arm.urdf": hashlib.sha256(urdf.read_bytes()).hexdigest()}
    assert _run(path, out) == 0
    before = read_table(out / "results.csv")
    # Heavier first link: same path, same scenario keys, other dynamics.
    original = urdf.read_text()
    edited, n = re.subn(r'<mass value="([0-9.]+)"', lambda m: f'<mass value="{float(m[1]) * 1.5}"', original, count=1)
    assert n == 1
    urdf.write_text(edited)
    assert [p.key for p in load_campaign(path).scenarios()] == [r["key"] for r in before]
    capsys.readouterr()
    assert _run(path, out) == 2
    err = capsys.readouterr().err
    assert "holds results of a different campaign" in err and "changed: urdf" in err and "arm.urdf" in err, err
    # A fresh worker process: this one's arm cache still holds the old arm (see below).
    assert main(["campaign", str(path), "--out", str(out), "--workers", "1", "--no-progress", "--restart"]) == 0
    after = read_table(out / "results.csv")
    assert [r["key"] for r in after] == [r["key"] for r in before]
    assert all(a["rms_error_joint1"] != b["rms_error_joint1"] for a, b in zip(after, before, strict=True))
    # the bundled arm's file is part of the identity too
    assert set(load_campaign(SMOKE).urdf_digests()) == {"paper"}


@pytest.mark.slow
def test_an_edited_urdf_is_re_read_in_the_same_process(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_bytes(paper_urdf_path().read_bytes())
    text = TINY.replace('scenario = "paper-fault-free"',
                        'scenario = "paper-fault-free"\narm = {kind = "urdf", name = "arm.urdf"}')
    path = _write(tmp_path, text)
    first = run_campaign(load_campaign(path), tmp_path / "a", workers=0, progress=False, summary=False)
    urdf.write_text(urdf.read_text().replace('<mass value="2.6"/>', '<mass value="3.9"/>', 1))
    second = run_campaign(load_campaign(path), tmp_path / "b", workers=0, progress=False, summary=False)
    assert first.complete and second.complete
    assert read_table(first.table)[0]["rms_error_joint1"] != read_table(second.table)[0]["rms_error_joint1"]


# ---------------------------------------------------------------------------- progress (tqdm)
def test_progress_bar_counts_done_failures_and_resumes(tmp_path):
    camp = Campaign({"scenario": "paper-fault-free", "duration": 0.6, "dt": 0.002},
                    vary={"disturbance.scale": [1.0, 1e7, 0.5]}, run={"chunk_size": 1}, name="bar")
    out = tmp_path / "bar"
    err = io.StringIO()
    run = run_campaign(camp, out, workers=0, progress=True, summary=False, stdout=io.StringIO(), stderr=err)
    assert run.counts == {"ok": 2, "diverged": 1, "error": 0}
    text = err.getvalue()
    assert "0/3" in text                          # drawn at the start
    final = text.replace("\r", "\n").strip().splitlines()[-1]
    assert "3/3" in final and "100%" in final and "diverged=1" in final and "error=0" in final, final
    # resumed with one scenario missing: the bar starts at 2 of 3
    log = out / "results.jsonl"
    log.write_text("".join(log.read_text().splitlines(keepends=True)[:2]))
    err = io.StringIO()
    run_campaign(camp, out, workers=0, progress=True, summary=False, stdout=io.StringIO(), stderr=err)
    text = err.getvalue()
    assert "2/3" in text and "1/3" not in text and "3/3" in text, text
    err = io.StringIO()      # --no-progress: nothing on stderr but the start-up warning (none here)
    run_campaign(camp, tmp_path / "quiet", workers=0, progress=False, summary=False, stdout=io.StringIO(),
                 stderr=err)
    assert err.getvalue() == ""


# ---------------------------------------------------------------------------- tables
@pytest.mark.slow
def test_parquet_beside_csv_with_list_valued_axes_as_lists(tmp_path):
    pd = pytest.importorskip("pandas")
    text = TINY + '[vary]\n"controller_arm.mass_scale" = [[1.0, 1.0], [1.05, 0.95]]\n'
    out = tmp_path / "out"
    assert _run(_write(tmp_path, text), out) == 0
    pq = pd.read_parquet(out / "results.parquet")
    csv = pd.read_csv(out / "results.csv")
    assert [list(v) for v in pq["controller_arm.mass_scale"]] == [[1.0, 1.0], [1.05, 0.95]] * 2
    assert [json.loads(v) for v in csv["controller_arm.mass_scale"]] == [[1.0, 1.0], [1.05, 0.95]] * 2
    assert list(pq.columns) == list(csv.columns)
    for c in ("index", "seed", "steps"):
        assert pq[c].dtype.kind == "i" and csv[c].dtype.kind == "i" and (pq[c] == csv[c]).all(), c
    for c in ("fault_peak_error", "rms_error_joint1", "rms_error_joint2", "fault.factor"):
        assert (pq[c] == csv[c]).all(), c         # the CSV's text round-trips the floats exactly
    assert pq["success"].dtype == bool and pq["fault.type"].tolist() == ["loss"] * 4


def test_missing_pandas_gives_the_install_hint_before_any_work(tmp_path, monkeypatch, capsys):
    # pandas is a dependency (a broken install lacks it); pyarrow, the tables extra, is
    # optional: tests/test_defects_r5_cli.py runs a campaign without it.
    monkeypatch.setitem(sys.modules, "pandas", None)       # import pandas -> ImportError
    out = tmp_path / "out"
    assert _run(_write(tmp_path), out) == 2
    err = capsys.readouterr().err
    assert "campaign tables need pandas" in err and "pip install pandas" in err
    assert not out.exists()


# ---------------------------------------------------------------------------- success
@pytest.mark.slow
def test_onsets_inside_the_start_up_window_are_warned_about(tmp_path, capsys):
    text = TINY.replace("onset = 0.5", "onset = [0.5, 2.5]").replace("duration = 1.0", "duration = 3.0")
    path, out = _write(tmp_path, text), tmp_path / "out"
    assert main(["campaign", str(path), "--out", str(out), "--dry-run"]) == 0
    err = capsys.readouterr().err
    assert "warning: 2 of 4 scenarios have a fault onset inside the start-up window" in err
    assert "metrics.steady_from = 2 s (onsets 0.5 s)" in err
    assert _run(path, out) == 0
    captured = capsys.readouterr()
    assert "start-up window" in captured.err
    assert (out / "summary.txt").read_text().startswith("warning: 2 of 4 scenarios have a fault onset")
    # a later start-up window set by the base: every onset inside it
    later = text.replace("dt = 0.002", "dt = 0.002\nmetrics = {steady_from = 2.6}")
    assert load_campaign(_write(tmp_path, later, "later.toml")).startup_warnings()[0].startswith("4 of 4")


# ---------------------------------------------------------------------------- expansion
def test_vary_key_through_a_value_is_refused():
    with pytest.raises(ScenarioError, match=r"'reference.type.x': reference.type is str 'paper', not a table"):
        Campaign({"scenario": "paper-fault-free", "duration": 1.0}, vary={"reference.type.x": [1]})


def test_a_bad_out_in_python_is_an_output_error_and_an_oserror(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(OutputError, match="is a file, not a folder") as info:
        run_campaign(load_campaign(_write(tmp_path)), tmp_path / "f", workers=0, progress=False)
    assert isinstance(info.value, OSError)


# ---------------------------------------------------------------------------- executor rules
def _task_raising_on_3(payload):
    if any(index == 3 for index, _, _ in payload["scenarios"]):
        raise MemoryError("no room for scenario 3")
    return run_chunk(payload)


def test_a_chunk_that_raises_is_split_and_only_its_culprit_is_an_error():
    camp = Campaign({"scenario": "paper-fault-free", "duration": 0.2, "dt": 0.002},
                    vary={"disturbance.scale": [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]}, name="raise")
    chunks = make_chunks(camp.scenarios(), 3, camp.base_dir)     # [0 1 2] [3 4 5]
    results, commits = {}, []

    def commit(chunk, res):
        commits.append(chunk.id)
        results.update({r["index"]: r for r in res["rows"]})

    make_executor(0, task=_task_raising_on_3).execute(chunks, commit)
    assert [results[i]["outcome"] for i in range(6)] == ["ok", "ok", "ok", "error", "ok", "ok"]
    assert results[3]["message"] == "MemoryError: no room for scenario 3"
    assert len(commits) == 4            # [0 1 2], then [3], [4], [5] alone


def test_numpy_values_in_a_python_campaign_are_plain_numbers(tmp_path):
    np = pytest.importorskip("numpy")
    camp = Campaign({"scenario": "paper-fault-free", "duration": np.float64(1.0), "dt": 0.002},
                    fault={"type": "bias", "joint": np.int64(1), "onset": 0.5, "bias": np.array([1.0, 2.0])},
                    vary={"controller_arm.mass_scale": [np.array([1.0, 1.0])]}, name="np", output={"worst": 2})
    plain = Campaign({"scenario": "paper-fault-free", "duration": 1.0, "dt": 0.002},
                     fault={"type": "bias", "joint": 1, "onset": 0.5, "bias": [1.0, 2.0]},
                     vary={"controller_arm.mass_scale": [[1.0, 1.0]]}, name="np", output={"worst": 2})
    assert camp.identity_hash() == plain.identity_hash()
    assert [p.key for p in camp.scenarios()] == [p.key for p in plain.scenarios()]
    run = run_campaign(camp, tmp_path / "np", workers=0, progress=False, stdout=io.StringIO())
    assert run.complete and len(run.summary.worst) == 2     # worst cases written as TOML
    assert all(path.is_file() for _, _, path, _ in run.summary.worst)


def test_people_read_joints_by_urdf_name(tmp_path):
    text = TINY.replace("joint = 1", "joint = [0, 1]").replace("factor = [0.2, 0.8]", "factor = 0.2")
    out = tmp_path / "out"
    run = run_campaign(load_campaign(_write(tmp_path, text)), out, workers=0, progress=False, stdout=io.StringIO())
    rows = read_table(out / "results.csv")
    assert [(r["fault.joint"], r["fault_joint_name"]) for r in rows] == [("0", "joint1"), ("1", "joint2")]
    assert "rms_error_joint1" in rows[0] and "rms_error_0" not in rows[0]
    assert "fault.joint = 1 (joint2)" in run.summary.text and "fault.joint = 0 (joint1)" in run.summary.text


def test_paths_of_a_base_scenario_file_in_another_folder_stay_valid(tmp_path):
    sub = tmp_path / "robots"
    (sub / "meshes").mkdir(parents=True)
    (sub / "arm.urdf").write_bytes(paper_urdf_path().read_bytes())
    (sub / "scenario.toml").write_text('duration = 1.0\ndt = 0.002\nreference = {type = "paper"}\n'
                                       '[arm]\nkind = "urdf"\nname = "arm.urdf"\npackage_dirs = ["meshes"]\n')
    path = _write(tmp_path, 'name = "paths"\n[base]\nscenario = "robots/scenario.toml"\n'
                            '[vary]\n"controller.gains.rho1" = [30.0]\n', "paths.toml")
    camp = load_campaign(path)
    assert camp.base["arm"] == {"kind": "urdf", "name": "robots/arm.urdf", "package_dirs": ["robots/meshes"]}
    assert camp.urdf_digests() == {"robots/arm.urdf": hashlib.sha256((sub / "arm.urdf").read_bytes()).hexdigest()}
    run = run_campaign(camp, tmp_path / "out", workers=0, progress=False, stdout=io.StringIO())
    worst = tomllib.loads(run.summary.worst[0][2].read_text())
    assert worst["arm"]["name"] == str((sub / "arm.urdf").resolve())            # stand-alone: absolute
    assert worst["arm"]["package_dirs"] == [str((sub / "meshes").resolve())]


@pytest.mark.skipif(not Path("/proc/self/fd").exists(), reason="needs /proc to tell which file is synced")
def test_a_full_disk_while_appending_exits_2_and_leaves_no_temporary_file(tmp_path, monkeypatch, capsys):
    import errno

    real_fsync = os.fsync

    def fsync(fd):   # the disk fills up when the first result is appended
        if os.readlink(f"/proc/self/fd/{fd}").endswith("results.jsonl"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    out = tmp_path / "out"
    assert _run(_write(tmp_path), out) == 2
    err = capsys.readouterr().err
    assert f"cannot append to {str(out / 'results.jsonl')!r}: No space left on device" in err, err
    # The line reached the file, only its fsync failed: it is read back (and resumed) as saved.
    assert "stopped by OutputError: 1 of 2 scenarios are saved" in err and "Traceback" not in err
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
