"""Issue 11, CLI / results / plots / packaging side: every defect has a test here that
failed before its fix."""

import ast
import errno
import importlib.metadata
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pinocchio
import pytest

from dsmc_pin import cli, results
from dsmc_pin.errors import OutputError, ResultFileError
from dsmc_pin.results import SimulationResult, load_result
from dsmc_pin.scenarios import Scenario, builtin_scenario

ROOT = Path(__file__).resolve().parents[1]

FAULTY_TOML = """
duration = 1.0
dt = 0.002

[disturbance]
type = "paper"

[[faults]]
type = "loss"
joint = "joint2"
onset = 0.5
factor = 0.5
"""


def _main(capsys, *args):
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def _small_result(seed_shift=0.0, duration=0.2) -> SimulationResult:
    r = builtin_scenario("paper-fault-free", duration=duration, dt=0.002).run()
    r.q = r.q + seed_shift
    return r


# ----------------------------------------------------------------------------- item 1
@pytest.mark.slow
def test_short_run_with_an_empty_steady_window_writes_everything(tmp_path, capsys):
    out = tmp_path / "x"
    rc, stdout, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "1", "--dt", "0.002",
                            "--out", out)
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["steady_max_error"] is None
    assert "steady max error   n/a" in stdout
    assert (out / "result.npz").is_file() and (out / "plots" / "tracking.png").is_file()


@pytest.mark.slow
def test_a_shorter_duration_drops_the_faults_after_it_with_a_note(tmp_path, capsys):
    rc, _, err = _main(capsys, "simulate", "paper-fault", "--duration", "25.5", "--dt", "0.005",
                       "--out", tmp_path / "p", "--no-plots")
    assert rc == 0, err
    assert "fault at 30 s; that fault is dropped" in err
    faults = json.loads((tmp_path / "p" / "metrics.json").read_text())["faults"]
    assert [(f["joint_name"], f["onset"]) for f in faults] == [("joint2", 25.0)]


def test_summary_tolerates_null_everywhere():
    m = {"rms_error": [0.1, None], "steady_max_error": None, "max_abs_torque": None,
         "torque_total_variation": [1.0, 2.0], "k_hat_final": None, "diverged": True, "diverged_time": None,
         "diverged_reason": "non-finite state", "wall_time_s": None, "steps": None,
         "faults": [{"joint": 1, "type": "loss", "onset": 1.0, "peak_error": None, "recovery_time": None}]}
    text = cli._summary(m, ["joint1", "joint2"])
    assert "[0.1, n/a]" in text and "loss on joint2 at 1 s" in text and "n/a" in text
    assert "window from 2 s" in text and "window from 5 s" in cli._summary(m, ["joint1", "joint2"], steady_from=5.0)


def test_divergence_before_2_s_prints_the_diverged_line(tmp_path, capsys):
    p = tmp_path / "div.toml"
    # The printed law, pushed hard, leaves the bounds within a second.
    p.write_text('duration = 1.5\ndt = 0.002\n[controller]\nname = "paper-printed"\n'
                 '[disturbance]\ntype = "paper"\nscale = 50.0\n[bounds]\nq_max = 2.0\n')
    rc, stdout, err = _main(capsys, "simulate", p, "--out", tmp_path / "d", "--no-plots")
    m = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert m["diverged"] and m["diverged_time"] < 1.5
    assert rc == 1 and "DIVERGED at t =" in err


# ----------------------------------------------------------------------------- item 2
def test_concurrent_saves_to_one_path_never_leave_a_broken_file(tmp_path):
    a, b = _small_result(0.0), _small_result(1.0)
    path = tmp_path / "result.npz"
    errors = []

    def writer(r):
        try:
            for _ in range(8):
                r.save(path)
        except Exception as exc:   # the old shared "result.npz.tmp" made os.replace fail here
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(r,)) for r in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    got = load_result(path)
    assert np.array_equal(got.q, a.q) or np.array_equal(got.q, b.q)
    assert [p.name for p in tmp_path.iterdir()] == ["result.npz"]


def test_a_folder_another_run_is_writing_is_refused(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    with cli.output_lock(out):
        rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.1", "--out", out, "--no-plots")
        assert rc == 2 and "another dsmc-pin run is writing" in err and "Traceback" not in err
        assert not (out / "result.npz").exists()
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.1", "--out", out, "--no-plots")
    assert rc == 0, err


def test_the_lock_is_held_across_processes(tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; from dsmc_pin.cli import output_lock\n"
                               f"with output_lock(Path({str(out)!r})):\n"
                               "    print('locked', flush=True); time.sleep(30)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutputError, match="another dsmc-pin run"):
            with cli.output_lock(out):
                pass
    finally:
        holder.kill()
        holder.wait()
    with cli.output_lock(out):     # released when its process is gone
        pass


@pytest.mark.slow
def test_a_new_run_replaces_the_old_runs_plots_and_result(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "plots").mkdir(parents=True)
    (out / "plots" / "old_figure.png").write_bytes(b"old")
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.2", "--dt", "0.002", "--out", out)
    assert rc == 0, err
    names = {p.name for p in (out / "plots").iterdir()}
    assert "old_figure.png" not in names and "tracking.png" in names
    assert not [p for p in out.iterdir() if p.name.startswith(".plots")]
    # --no-plots: the old plots go (they would pass for this run's)
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.2", "--dt", "0.002", "--out", out,
                       "--no-plots")
    assert rc == 0 and not (out / "plots").exists()
    # a run that records nothing removes the old result.npz
    p = tmp_path / "metrics_only.toml"
    p.write_text("duration = 0.2\ndt = 0.002\nrecord_every = 0\n")
    rc, stdout, err = _main(capsys, "simulate", p, "--out", out)
    assert rc == 0, err
    assert not (out / "result.npz").exists() and (out / "metrics.json").is_file()
    assert "nothing recorded" in stdout


# ----------------------------------------------------------------------------- item 3
@pytest.mark.parametrize("make,match", [
    (lambda d: d / "afile", "is a file, not a folder"),
    (lambda d: d / "afile" / "sub", "lies under"),
    (lambda d: "", "empty path"),
    (lambda d: "/proc/dsmc-pin-test", "cannot be written"),
])
def test_bad_output_destinations_exit_2(tmp_path, capsys, make, match):
    (tmp_path / "afile").write_text("x")
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.1", "--out", make(tmp_path),
                       "--no-plots")
    assert rc == 2 and re.search(match, err) and "Traceback" not in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder_exits_2(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.1", "--out", ro, "--no-plots")
    finally:
        ro.chmod(0o700)
    assert rc == 2 and "cannot" in err


def test_full_disk_exits_2_and_leaves_no_temporary_file(tmp_path, capsys, monkeypatch):
    def full(fh, arrays, compress=False):
        fh.write(b"PK\x03\x04 half a member")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(results, "_write_npz", full)
    out = tmp_path / "full"
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.1", "--out", out, "--no-plots")
    assert rc == 2 and "No space left on device" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == [".lock"]


# ----------------------------------------------------------------------------- item 5
def test_zlib_corrupt_npz_is_a_result_file_error(tmp_path):
    import io
    import zipfile

    path = tmp_path / "r.npz"
    _small_result().save(path, compress=True)
    raw = path.read_bytes()
    info = zipfile.ZipFile(io.BytesIO(raw)).infolist()[0]
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for off in range(start, start + info.compress_size):
        bad = bytearray(raw)
        bad[off] ^= 0xFF
        try:
            with np.load(io.BytesIO(bytes(bad)), allow_pickle=False) as z:
                [z[k] for k in z.files]
        except zlib.error:
            break
        except Exception:
            continue
    else:
        pytest.fail("no single-byte corruption gave a zlib error")
    path.write_bytes(bytes(bad))
    with pytest.raises(ResultFileError, match="truncated or corrupt"):
        load_result(path)


def test_a_stored_result_file_with_a_flipped_byte_is_a_result_file_error(tmp_path):
    """The default file's members are stored, not deflated: a corrupt byte is caught by
    the member's CRC-32 (every byte of the first member tried)."""
    import io
    import zipfile

    path = tmp_path / "r.npz"
    _small_result().save(path)
    raw = path.read_bytes()
    info = zipfile.ZipFile(io.BytesIO(raw)).infolist()[0]
    assert info.compress_type == zipfile.ZIP_STORED
    # the member's data follow its local header (30 bytes, then its own name and extra
    # field, whose lengths are at bytes 26-29 of it)
    h = info.header_offset
    start = h + 30 + int.from_bytes(raw[h + 26:h + 28], "little") + int.from_bytes(raw[h + 28:h + 30], "little")
    for off in range(start, start + info.compress_size):
        bad = bytearray(raw)
        bad[off] ^= 0xFF
        path.write_bytes(bytes(bad))
        with pytest.raises(ResultFileError, match="truncated or corrupt"):
            load_result(path)


@pytest.mark.parametrize("compress", [False, True])
def test_a_result_file_holds_what_numpy_savez_writes(tmp_path, monkeypatch, compress):
    """The result's own zip writer gives numpy's file: the same members in the same
    order, with the same .npy bytes (size and CRC of the member) as np.savez of the same
    arrays (stored), or with ``compress`` as np.savez_compressed (deflated, at a faster
    zlib level)."""
    import zipfile

    given = {}
    write = results._write_npz

    def capture(fh, arrays, compress):
        given.update(arrays)
        write(fh, arrays, compress)

    monkeypatch.setattr(results, "_write_npz", capture)
    r = _small_result()
    ours = r.save(tmp_path / "ours.npz", compress=compress)
    (np.savez_compressed if compress else np.savez)(tmp_path / "numpy.npz", **given)
    with zipfile.ZipFile(ours) as a, zipfile.ZipFile(tmp_path / "numpy.npz") as b:
        got, want = a.infolist(), b.infolist()
        assert [i.filename for i in got] == [i.filename for i in want] == [f"{k}.npy" for k in given]
        kind = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
        assert all(i.compress_type == kind for i in got) and all(i.compress_type == kind for i in want)
        assert [(i.file_size, i.CRC) for i in got] == [(i.file_size, i.CRC) for i in want]
    back = load_result(ours)
    assert np.array_equal(back.q, r.q) and np.array_equal(back.tau_cmd, r.tau_cmd)


def test_replay_of_metrics_json_says_what_to_give(tmp_path, capsys):
    out = tmp_path / "x"
    assert _main(capsys, "simulate", "paper-fault-free", "--duration", "0.1", "--out", out, "--no-plots")[0] == 0
    rc, _, err = _main(capsys, "replay", out / "metrics.json", "--html", tmp_path / "r.html")
    assert rc == 2 and "metrics.json" in err and "result.npz" in err
    assert "pickle" not in err


# ----------------------------------------------------------------------------- item 6
@pytest.mark.slow
def test_waiting_without_a_terminal_waits_for_a_signal():
    code = "from dsmc_pin.cli import _wait_for_stop\n_wait_for_stop('replay streamed')\nprint('stopped', flush=True)"
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert "serving until SIGINT or SIGTERM" in line, (line, p.stderr.read() if p.poll() is not None else "")
        time.sleep(0.3)
        assert p.poll() is None            # still serving: no EOFError
        p.send_signal(signal.SIGTERM)
        rest, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0 and "stopped" in rest and "EOFError" not in err


# ----------------------------------------------------------------------------- item 8
def test_absurd_time_steps_and_durations_exit_2(tmp_path, capsys):
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--dt", "1e-300", "--out", tmp_path / "a")
    assert rc == 2 and "plant steps" in err and "Traceback" not in err
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "1e12", "--out", tmp_path / "b")
    assert rc == 2 and "plant steps" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()   # refused before touching --out


def test_memory_error_is_reported_as_memory_not_as_a_urdf_problem(tmp_path, capsys, monkeypatch):
    def oom(self, progress=None):
        raise MemoryError

    monkeypatch.setattr(Scenario, "run_outcome", oom)
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.1", "--out", tmp_path / "m")
    assert rc == 2 and "out of memory" in err and "URDF" not in err


def test_long_single_runs_get_a_progress_bar():
    sc = builtin_scenario("paper-fault-free", duration=400.0)
    assert cli._progress_bar(sc, False) == (None, None)            # --no-progress
    bar, progress = cli._progress_bar(sc, True)
    try:
        assert bar.delay == cli.PROGRESS_AFTER_S == 5.0            # shown once the run has taken 5 s
        progress(100_000, 400_000)
        assert bar.n == pytest.approx(100.0) and bar.total == 400.0
        progress(400_000, 400_000)
        assert bar.n == pytest.approx(400.0)
    finally:
        bar.close()
    calls = []
    builtin_scenario("paper-fault-free", duration=2.0, dt=0.002).run_outcome(progress=lambda k, n: calls.append((k, n)))
    assert calls and calls[-1] == (1000, 1000)


# ----------------------------------------------------------------------------- items 13, 16
def test_metrics_json_writes_nan_and_inf_as_null_and_names_joints():
    def strict(c):
        raise ValueError(f"invalid JSON constant {c}")

    m = {"rms_error": [float("nan"), 0.1], "x": np.float64("inf"), "n": np.int64(3),
         "faults": [{"joint": 1, "type": "loss", "onset": 0.5}]}
    text = results.metrics_json(m, ["joint1", "joint2"])
    back = json.loads(text, parse_constant=strict)
    assert back["rms_error"] == [None, 0.1] and back["x"] is None and back["n"] == 3
    assert back["faults"][0]["joint"] == 1 and back["faults"][0]["joint_name"] == "joint2"


def test_nan_in_metadata_is_saved_as_null(tmp_path):
    r = _small_result()
    r.meta["metrics"] = {**r.metrics, "custom": float("nan")}
    r.save(tmp_path / "r.npz")
    with np.load(tmp_path / "r.npz") as z:
        text = str(z["meta"])
    assert "NaN" not in text
    assert load_result(tmp_path / "r.npz").metrics["custom"] is None


def test_cli_names_faults_by_joint_name_and_metrics_json_has_both(tmp_path, capsys):
    p = tmp_path / "f.toml"
    p.write_text(FAULTY_TOML)
    rc, stdout, err = _main(capsys, "simulate", p, "--out", tmp_path / "f", "--no-plots")
    assert rc == 0, err
    f = json.loads((tmp_path / "f" / "metrics.json").read_text())["faults"][0]
    assert f["joint"] == 1 and f["joint_name"] == "joint2"
    assert "fault loss on joint2 at 0.5 s" in stdout
    assert "joint 1" not in stdout


# ----------------------------------------------------------------------------- item 17
def test_version_flag(tmp_path):
    # cwd: not the repository, whose source tree would shadow an installed wheel (and its bridge)
    p = subprocess.run([sys.executable, "-m", "dsmc_pin.cli", "--version"], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    from dsmc_pin import native

    assert p.returncode == 0
    first, second = p.stdout.strip().splitlines()
    assert first == f"dsmc-pin {importlib.metadata.version('dsmc-pin')}"
    assert second == f"Pinocchio {pinocchio.__version__}; native bridge: {native.STATUS}"


def test_every_option_has_help_and_help_has_no_markup():
    parser = cli.build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sub in subs.choices.items():
        for action in sub._actions:
            if action.dest == "help":
                continue
            assert action.help, f"{name} {action.option_strings or action.dest} has no help text"
        text = sub.format_help()
        assert "`" not in text and "**" not in text, name
    s = subs.choices["simulate"].format_help()
    for unit_opt in ("--duration S", "--dt S", "--control-dt S"):
        assert unit_opt in s
    assert "simulated time, s" in s


def test_readme_stands_alone_and_uses_the_venv_command():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "../shared" not in text
    assert "Fault tolerant control based on dynamic sliding mode for space manipulator" in text.replace("\n", " ")
    for block in re.findall(r"```sh\n(.*?)```", text, re.S):
        for line in block.splitlines():
            assert not line.lstrip().startswith("dsmc-pin"), f"README runs dsmc-pin without .venv/bin: {line}"
    assert ".venv/bin/dsmc-pin" in text


# ----------------------------------------------------------------------------- item 19
def _figure_result():
    sc = builtin_scenario("paper-fault-free", duration=3.0, dt=0.002,
                          faults=[{"type": "loss", "joint": "joint2", "onset": 2.5, "factor": 0.5}],
                          metrics={"threshold": 0.05})
    return sc.run()


@pytest.mark.slow
def test_plots_draw_the_runs_threshold_onset_legend_and_sliding_units():
    r = _figure_result()
    figs = r.plot()
    err_ax = figs["error"].axes[1]
    levels = [ln.get_ydata()[0] for ln in err_ax.get_lines() if len(set(ln.get_ydata())) == 1]
    assert 0.05 in levels and 0.01 not in levels
    labels = [t.get_text() for t in figs["tracking"].axes[0].get_legend().get_texts()]
    assert any("fault joint2 at 2.5 s" in x for x in labels)
    ylabels = [ax.get_ylabel() for ax in figs["sliding"].axes]
    assert any("[rad/s]" in y for y in ylabels) and any("[rad/s²]" in y for y in ylabels)
    # the y range is fitted to the steady part, so the start-up transient does not hide it
    s_ax = figs["sliding"].axes[0]
    late = r.sliding["s"][r.t >= 2.0]
    lo, hi = s_ax.get_ylim()
    assert hi - lo < 0.5 * (r.sliding["s"].max() - r.sliding["s"].min())
    assert lo <= late.min() and hi >= late.max()
    import matplotlib.pyplot as plt

    plt.close("all")


def test_chattering_torques_get_their_own_panel():
    from dsmc_pin.plotting import _plt, _torque_comparison

    runs = {c: builtin_scenario("paper-fault-free", duration=1.0, dt=0.002, controller={"name": c}).run()
            for c in ("dsmc", "smc-sign")}
    fig = _torque_comparison(_plt(), runs, "fault-free")
    axes = np.array(fig.axes).reshape(2, 2)
    for j in range(2):
        left = {ln.get_label() for ln in axes[j, 0].get_lines()}
        right = {ln.get_label() for ln in axes[j, 1].get_lines()}
        assert "dsmc" in left and "smc-sign" not in left and "smc-sign" in right
        # the smooth panel's range is set by the smooth controller after start-up, not by the chatter
        top = np.abs(runs["dsmc"].tau_cmd[runs["dsmc"].t >= 0.5, j]).max()
        assert axes[j, 0].get_ylim()[1] == pytest.approx(1.15 * top)
    _plt().close(fig)


# ----------------------------------------------------------------------------- issue 12: to_pandas
@pytest.mark.slow
def test_to_pandas_holds_every_history_by_quantity_and_joint(tmp_path):
    pd = pytest.importorskip("pandas")
    r = _figure_result()
    df = r.to_pandas()
    assert df.index.name == "t" and np.array_equal(df.index.to_numpy(), r.t)
    np.testing.assert_array_equal(df["q"]["joint2"].to_numpy(), r.q[:, 1])
    np.testing.assert_array_equal(df["error"]["joint1"].to_numpy(), r.q[:, 0] - r.q_ref[:, 0])
    np.testing.assert_array_equal(df["k_hat"]["joint2"].to_numpy(), r.estimates["k_hat"][:, 1])
    fa = df["fault_active"]
    assert fa.shape == (r.t.size, 1) and fa.iloc[:, 0].to_numpy().tolist() == r.fault_active[:, 0].tolist()
    pytest.importorskip("pyarrow")
    df.to_parquet(tmp_path / "r.parquet")
    back = pd.read_parquet(tmp_path / "r.parquet")
    np.testing.assert_array_equal(back["tau_cmd"]["joint1"].to_numpy(), r.tau_cmd[:, 0])


# ----------------------------------------------------------------------------- item 16: replay panel
def test_replay_text_names_the_joint_once():
    from dsmc_pin.viz.replay import fault_text

    assert fault_text("joint2", "k = 0.5 from 25 s") == "joint2: k = 0.5 from 25 s"
    assert fault_text("joint2", "joint2: k = 0.5 from 25 s") == "joint2: k = 0.5 from 25 s"


# ----------------------------------------------------------------------------- item 23
def _declared() -> set[str]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"]) + [r for extra in project["optional-dependencies"].values() for r in extra]
    return {re.split(r"[ <>=;!~\[]", r, maxsplit=1)[0].lower().replace("_", "-") for r in reqs}


@pytest.mark.slow
def test_every_third_party_import_is_declared_with_bounds():
    stdlib = set(sys.stdlib_module_names)
    imported = set()
    for path in (ROOT / "dsmc_pin").rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    imported -= stdlib | {"dsmc_pin", "tomli"}         # tomli: the Python 3.10 fallback, declared with a marker
    # Which distribution installs each top-level module (cmeel wheels such as pin install
    # under cmeel.prefix/.../site-packages/, which packages_distributions() does not see).
    dists: dict[str, set[str]] = {}
    for dist in importlib.metadata.distributions():
        name = dist.metadata["Name"]          # once per distribution: reading METADATA is slow
        for f in dist.files or ():
            parts = Path(str(f)).parts
            top = parts[parts.index("site-packages") + 1] if "site-packages" in parts[:-1] else parts[0]
            dists.setdefault(top.removesuffix(".py"), set()).add(name)
    dists.setdefault("distributed", set()).add("dask")          # declared as dask[distributed]
    declared = _declared()
    missing = {}
    for mod in sorted(imported):
        names = {d.lower().replace("_", "-") for d in dists.get(mod, {mod})}
        if not names & declared:
            missing[mod] = sorted(names)
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    for req in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]:
        assert ">=" in req and ("<" in req.split(";")[0].replace("<=", "") or "python_version" in req), req


def test_licence_all_and_version():
    import dsmc_pin

    text = (ROOT / "LICENSE").read_text()
    assert "BSD 3-Clause" in text and "dsmc-pin developers" in text and "2026" in text
    assert all(hasattr(dsmc_pin, name) for name in dsmc_pin.__all__)
    assert dsmc_pin.__version__ == importlib.metadata.version("dsmc-pin")
    assert not math.isnan(float(dsmc_pin.__version__.split(".")[0]))
