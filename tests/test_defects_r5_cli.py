"""Issue 22, command line / campaign output / newcomer's path: every item fixed here has a
test in this file that failed before its fix (the item numbers are the issue's)."""

import contextlib
import errno
import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from dsmc_pin import cli
from dsmc_pin.campaigns import read_results, read_table
from dsmc_pin.errors import ParameterError
from dsmc_pin.results import load_result

ROOT = Path(__file__).resolve().parents[1]
LONG = "a" * 300            # one path component longer than any Linux filesystem's NAME_MAX (255)

#: A short scenario (0.2 s at dt = 2 ms, 100 periods).
SHORT = 'duration = 0.2\ndt = 0.002\n'

#: A campaign of two 0.2 s scenarios (one chunk each).
TWO = """
name = "two"
seed = 5
[base]
scenario = "paper-fault-free"
duration = 0.2
dt = 0.002
metrics = { steady_from = 0.05 }
[fault]
type = "loss"
joint = 1
onset = 0.1
factor = [0.2, 0.8]
[run]
chunk_size = 1
"""


def _main(capsys, *args):
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def _write(tmp_path, text, name):
    p = tmp_path / name
    p.write_text(text)
    return p


def _campaign(capsys, path, out, *extra):
    return _main(capsys, "campaign", path, "--out", out, "--workers", "0", "--no-progress", *extra)


@pytest.fixture(scope="module")
def result_file(tmp_path_factory):
    """A short run's result.npz (paper-fault-free, 0.2 s)."""
    from dsmc_pin.scenarios import builtin_scenario

    path = tmp_path_factory.mktemp("result") / "result.npz"
    builtin_scenario("paper-fault-free", duration=0.2, dt=0.002).run().save(path)
    return path


# ----------------------------------------------------------------------------- item 1
@pytest.mark.parametrize("argv", [
    lambda t, r: ["simulate", "paper-fault-free", "--duration", "0.2", "--out", t / LONG],
    lambda t, r: ["simulate", "paper-fault-free", "--duration", "0.2", "--out", t / LONG / "run"],
    lambda t, r: ["simulate", t / f"{LONG}.toml", "--out", t / "o"],
    lambda t, r: ["simulate", t / "missing" / LONG / "s.toml", "--out", t / "o"],
    lambda t, r: ["replay", t / f"{LONG}.npz", "--html", t / "x.html"],
    lambda t, r: ["replay", r, "--html", t / f"{LONG}.html"],
    lambda t, r: ["replay", r, "--urdf", t / f"{LONG}.urdf", "--html", t / "x.html"],
    lambda t, r: ["campaign", t / f"{LONG}.toml", "--out", t / "c"],
    lambda t, r: ["campaign", ROOT / "campaigns" / "smoke.toml", "--out", t / LONG],
], ids=["simulate-out", "simulate-out-parent", "scenario", "scenario-under-missing", "result", "html", "urdf",
        "campaign-file", "campaign-out"])
def test_a_name_longer_than_the_filesystem_allows_is_a_clean_error(tmp_path, capsys, result_file, argv):
    rc, _, err = _main(capsys, *argv(tmp_path, result_file))
    assert rc == 2, err
    assert "Traceback" not in err and err.startswith("dsmc-pin: error: "), err
    assert re.search(r"is 30\d bytes long", err) and "at most 255" in err, err
    assert len(err) < 600, err                  # the 300-character name is shortened in the message
    assert sorted(p.name for p in tmp_path.iterdir()) == []       # nothing was created


# ----------------------------------------------------------------------------- item 2
def _mount_tmpfs(path: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_a_campaign_on_a_disk_that_fills_up_exits_2_keeps_its_results_and_resumes(tmp_path, capsys):
    """For real: a 16 KiB tmpfs (root only; skipped otherwise).  tmpfs counts whole 4 KiB
    pages, and .lock, campaign.json and campaign.toml take one each, so results.jsonl
    gets one page: a few rows fit, the next one is cut short by ENOSPC."""
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "16k"):
        pytest.skip("cannot mount a tmpfs (needs root); test_a_full_disk_at_the_write_boundary injects it")
    try:
        text = TWO.replace("factor = [0.2, 0.8]", "factor = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]")
        path = _write(tmp_path, text, "nine.toml")
        out = disk / "c"
        rc, stdout, err = _campaign(capsys, path, out)
        assert rc == 2, err
        assert "Traceback" not in err and "No space left on device" in err, err
        saved = read_results(out)
        assert 1 <= len(saved) < 9, len(saved)
        log = (out / "results.jsonl").read_bytes()
        assert log.endswith(b"\n") and log.count(b"\n") == len(saved)     # no torn line left behind
        assert f"{len(saved)} of 9 scenarios are saved" in err, err
        subprocess.run(["mount", "-o", "remount,size=4m", str(disk)], check=True)
        rc, stdout, err = _campaign(capsys, path, out)
        assert rc == 0, err
        assert f"{len(saved)} already done, {9 - len(saved)} to run" in stdout
        assert len(read_table(out / "results.csv")) == 9
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_a_full_disk_at_the_write_boundary(tmp_path, capsys, monkeypatch):
    """The same at the write boundary (any machine): the disk fills while the second row
    is being appended; the first write takes 100 bytes, the next fails with ENOSPC."""
    from dsmc_pin.campaigns import store

    real_write = os.write
    state = {"rows": 0, "torn": False}

    def write(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("results.jsonl"):
            if state["rows"] >= 1:
                if not state["torn"]:
                    state["torn"] = True
                    return real_write(fd, bytes(data[:100]))
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            state["rows"] += 1
        return real_write(fd, data)

    if not Path("/proc/self/fd").exists():
        pytest.skip("needs /proc to tell which file is written")
    monkeypatch.setattr(store.os, "write", write)
    out = tmp_path / "c"
    rc, _, err = _campaign(capsys, _write(tmp_path, TWO, "two.toml"), out)
    assert rc == 2 and "Traceback" not in err, err
    assert f"cannot append to {str(out / 'results.jsonl')!r}: No space left on device" in err, err
    assert state["torn"]
    log = (out / "results.jsonl").read_bytes()
    assert log.endswith(b"\n") and log.count(b"\n") == 1            # the torn second row was cut off
    assert len(read_results(out)) == 1 and "1 of 2 scenarios are saved" in err


# ----------------------------------------------------------------------------- item 3
def test_scheduler_without_dask_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)     # import distributed -> ImportError
    monkeypatch.setitem(sys.modules, "dask", None)
    rc, _, err = _main(capsys, "campaign", _write(tmp_path, TWO, "two.toml"), "--out", tmp_path / "c",
                       "--scheduler", "tcp://127.0.0.1:8786", "--no-progress")
    assert rc == 2 and "Traceback" not in err, err
    assert 'pip install "dsmc-pin[cluster]"' in err and "Dask" in err, err


def test_the_dask_example_without_dask_names_the_extra(tmp_path, capsys, monkeypatch):
    import importlib.util

    spec = importlib.util.spec_from_file_location("dask_campaign_example", ROOT / "examples" / "dask_campaign.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    monkeypatch.setitem(sys.modules, "distributed", None)
    monkeypatch.setitem(sys.modules, "dask", None)
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(SystemExit) as exc:
        example.main(["--out", str(tmp_path / "c")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert 'pip install "dsmc-pin[cluster]"' in err, err


# ----------------------------------------------------------------------------- item 5
@pytest.mark.parametrize("value", ["-1", "-8"])
def test_negative_workers_are_refused(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exc:
        cli.main(["campaign", str(_write(tmp_path, TWO, "two.toml")), "--out", str(tmp_path / "c"),
                  "--workers", value, "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--workers" in err and ">= 0" in err and "0 runs in this process" in err, err
    assert not (tmp_path / "c").exists()


def test_negative_workers_are_refused_in_python(tmp_path):
    from dsmc_pin.campaigns import Campaign, run_campaign
    from dsmc_pin.campaigns.runner import make_executor

    with pytest.raises(ParameterError, match="workers"):
        make_executor(workers=-1)
    camp = Campaign.from_dict(tomllib.loads(TWO))
    with pytest.raises(ParameterError, match="workers"):
        run_campaign(camp, tmp_path / "c", workers=-1, progress=False)
    assert not (tmp_path / "c").exists()


# ----------------------------------------------------------------------------- item 6
def test_diagnosis_with_a_controller_without_residual_is_warned_once(tmp_path, capsys):
    p = _write(tmp_path, SHORT + '[controller]\nname = "ctc-pid"\n[diagnosis]\nenabled = true\n', "d.toml")
    rc, _, err = _main(capsys, "simulate", p, "--out", tmp_path / "d", "--no-plots")
    assert rc == 0, err
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 1, err
    assert "'ctc-pid'" in warnings[0] and "[diagnosis]" in warnings[0] and "residual" in warnings[0]
    m = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert m["diagnosis"].startswith("not run: ")


def test_diagnosis_with_the_dsmc_is_not_warned(tmp_path, capsys):
    p = _write(tmp_path, SHORT + '[diagnosis]\nenabled = true\n', "d.toml")
    rc, _, err = _main(capsys, "simulate", p, "--out", tmp_path / "d", "--no-plots")
    assert rc == 0 and "warning" not in err, err


# ----------------------------------------------------------------------------- item 9
def _campaign_folder(path: Path) -> Path:
    path.mkdir()
    (path / "campaign.json").write_text('{"identity_hash": "x"}')
    (path / "results.jsonl").write_text('{"key": "a", "outcome": "ok"}\n')
    (path / "plots").mkdir()
    (path / "plots" / "success_rate.png").write_bytes(b"png")
    return path


def _simulate_folder(path: Path) -> Path:
    path.mkdir()
    (path / "metrics.json").write_text("{}")
    (path / "result.npz").write_bytes(b"PK")
    (path / "plots").mkdir()
    (path / "plots" / "tracking.png").write_bytes(b"png")
    return path


def _tree(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_simulate_into_a_campaign_folder_is_refused(tmp_path, capsys):
    out = _campaign_folder(tmp_path / "camp")
    before = _tree(out)
    rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.2", "--dt", "0.002", "--out", out)
    assert rc == 2 and "Traceback" not in err, err
    assert "holds a campaign" in err and "campaign.json" in err and "result.npz" in err, err
    assert _tree(out) == before


@pytest.mark.parametrize("restart", [False, True])
def test_a_campaign_into_a_simulate_folder_is_refused(tmp_path, capsys, restart):
    out = _simulate_folder(tmp_path / "run")
    before = _tree(out)
    rc, _, err = _campaign(capsys, _write(tmp_path, TWO, "two.toml"), out, *(["--restart"] if restart else []))
    assert rc == 2 and "Traceback" not in err, err
    assert "holds the run of `dsmc-pin simulate`" in err and "results.jsonl" in err, err
    assert _tree(out) == before


# ----------------------------------------------------------------------------- item 16
@pytest.mark.parametrize("command", ["simulate", "campaign", "replay"])
@pytest.mark.parametrize("target, kind", [("folder", "a folder"), ("/dev/null", "a character device")])
def test_an_input_that_is_not_a_file_says_what_it_is(tmp_path, capsys, command, target, kind):
    path = tmp_path / "adir.toml" if target == "folder" else Path(target)
    if target == "folder":
        path.mkdir()
    extra = ["--html", tmp_path / "x.html"] if command == "replay" else ["--out", tmp_path / "o"]
    rc, _, err = _main(capsys, command, path, *extra)
    assert rc == 2 and "Traceback" not in err, err
    assert f"{str(path)!r} is {kind}, not a file" in err and "not found" not in err, err
    assert "expected" in err


def test_a_urdf_folder_given_to_replay_says_what_it_is(tmp_path, capsys, result_file):
    (tmp_path / "arm").mkdir()
    rc, _, err = _main(capsys, "replay", result_file, "--urdf", tmp_path / "arm", "--html", tmp_path / "x.html")
    assert rc == 2 and f"--urdf {str(tmp_path / 'arm')!r} is a folder, not a file" in err, err


def test_a_missing_file_still_says_not_found(tmp_path, capsys):
    rc, _, err = _main(capsys, "simulate", tmp_path / "nope.toml", "--out", tmp_path / "o")
    assert rc == 2 and "not found" in err, err


# ----------------------------------------------------------------------------- item 19
RP_URDF = """<?xml version="1.0"?>
<robot name="rp">
  <link name="base"/>
  <link name="l1">
    <inertial><origin xyz="0.2 0 0"/><mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.03"/></inertial>
  </link>
  <link name="l2">
    <inertial><origin xyz="0.1 0 0"/><mass value="1.0"/>
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="l1"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="200" velocity="10"/>
  </joint>
  <joint name="slide" type="prismatic">
    <parent link="l1"/><child link="l2"/><origin xyz="0.4 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.3" upper="0.3" effort="200" velocity="2"/>
  </joint>
</robot>
"""

RP_TOML = SHORT + """
[arm]
kind = "urdf"
name = "rp.urdf"
[reference]
type = "sinusoid"
amplitude = [0.2, 0.05]
frequency = [1.0, 1.0]
[disturbance]
type = "none"
[[faults]]
type = "loss"
joint = "slide"
onset = 0.1
factor = 0.5
"""


def test_joint_units_follow_the_joint_type(tmp_path):
    from dsmc_pin import Arm

    _write(tmp_path, RP_URDF, "rp.urdf")
    arm = Arm.from_urdf(tmp_path / "rp.urdf")
    assert cli.joint_units(arm) == ["rad", "m"]
    assert cli.joint_units(Arm.paper()) == ["rad", "rad"]


def test_a_prismatic_joint_is_printed_in_metres_and_newtons(tmp_path, capsys):
    _write(tmp_path, RP_URDF, "rp.urdf")
    p = _write(tmp_path, RP_TOML, "rp.toml")
    rc, out, err = _main(capsys, "simulate", p, "--out", tmp_path / "o", "--no-plots")
    assert rc == 0, err
    lines = {line.split("  ")[1].strip() if line.startswith("  ") else line: line for line in out.splitlines()}
    rms = next(v for k, v in lines.items() if k.startswith("rms error"))
    assert re.search(r"\[\S+ rad, \S+ m\]$", rms), rms
    cmd = next(v for k, v in lines.items() if k.startswith("max |u| commanded"))
    assert re.search(r"\[\S+ N·m, \S+ N\]$", cmd), cmd
    tv = next(v for k, v in lines.items() if k.startswith("torque TV"))
    assert re.search(r"\[\S+ N·m/s, \S+ N/s\]$", tv), tv
    fault = next(v for v in out.splitlines() if "fault loss on slide" in v)
    assert re.search(r"peak \S+ m,", fault), fault
    assert " rad" not in fault


# ----------------------------------------------------------------------------- item 20
def test_the_summary_labels_commanded_and_prints_applied_torque(tmp_path, capsys):
    p = _write(tmp_path, SHORT + '[[faults]]\ntype = "loss"\njoint = "joint2"\nonset = 0.0\nfactor = 0.5\n', "f.toml")
    rc, out, err = _main(capsys, "simulate", p, "--out", tmp_path / "o", "--no-plots")
    assert rc == 0, err
    r = load_result(tmp_path / "o" / "result.npz")
    cmd = np.abs(r.tau_cmd).max(axis=0)
    applied = np.abs(r.tau_applied).max(axis=0)
    assert applied[1] < 0.6 * cmd[1]             # k = 0.5 on joint2: the two differ
    assert "max |u|            " not in out
    assert f"max |u| commanded  [{cmd[0]:.3g}, {cmd[1]:.3g}] N·m" in out, out
    assert f"max |u| applied    [{applied[0]:.3g}, {applied[1]:.3g}] N·m" in out, out


def test_applied_torque_without_recorded_samples_is_in_the_metrics(tmp_path, capsys):
    """The metrics hold the applied torque's maximum over every period (not only the
    recorded samples): with record_every = 0 the summary still prints it, and it equals
    the recorded run's."""
    p = _write(tmp_path, SHORT + "record_every = 0\n", "f.toml")
    rc, out, err = _main(capsys, "simulate", p, "--out", tmp_path / "o", "--no-plots")
    assert rc == 0, err
    rec = _write(tmp_path, SHORT, "g.toml")
    rc, out2, err = _main(capsys, "simulate", rec, "--out", tmp_path / "o2", "--no-plots")
    applied = np.abs(load_result(tmp_path / "o2" / "result.npz").tau_applied).max(axis=0)
    assert f"max |u| applied    [{applied[0]:.3g}, {applied[1]:.3g}] N·m" in out, out


# ----------------------------------------------------------------------------- item 23
@contextlib.contextmanager
def _umask(mask):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


@pytest.mark.parametrize("mask, mode", [(0o022, 0o755), (0o027, 0o750)])
def test_simulate_plots_folder_honours_the_umask(tmp_path, capsys, mask, mode):
    with _umask(mask):
        rc, _, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.2", "--dt", "0.002",
                           "--out", tmp_path / "o")
    assert rc == 0, err
    assert stat.S_IMODE((tmp_path / "o" / "plots").stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "o" / "plots" / "tracking.png").stat().st_mode) == mode & 0o666


@pytest.mark.slow
def test_campaign_plots_folder_honours_the_umask(tmp_path, capsys):
    with _umask(0o027):
        rc, _, err = _campaign(capsys, _write(tmp_path, TWO, "two.toml"), tmp_path / "c")
    assert rc == 0, err
    assert stat.S_IMODE((tmp_path / "c" / "plots").stat().st_mode) == 0o750


# ----------------------------------------------------------------------------- item 24
@pytest.mark.parametrize("given, written", [
    ("folder/", "folder/replay.html"),
    ("existing", "existing/replay.html"),
    ("out", "out.html"),
    ("run.v2", "run.v2.html"),
    ("page.htm", "page.htm"),
    ("page.HTML", "page.HTML"),
])
def test_html_suffix_and_folder_rule(tmp_path, capsys, result_file, given, written):
    (tmp_path / "existing").mkdir()
    arg = str(tmp_path / given) + ("/" if given.endswith("/") else "")
    rc, out, err = _main(capsys, "replay", result_file, "--html", arg)
    assert rc == 0, err
    assert (tmp_path / written).is_file(), sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert f"wrote {tmp_path / written} " in out


def test_html_rule_is_in_the_help(capsys):
    with pytest.raises(SystemExit):
        cli.main(["replay", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "replay.html" in text and ".html is appended" in text


# ----------------------------------------------------------------------------- item 25
def test_simulate_without_out_writes_to_out_slash_the_scenario_name(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = _main(capsys, "simulate", "paper-fault-free", "--duration", "0.2", "--dt", "0.002", "--no-plots")
    assert rc == 0, err
    assert (tmp_path / "out" / "paper-fault-free" / "metrics.json").is_file()
    _write(tmp_path, SHORT + 'name = "my run/1"\n', "s.toml")
    rc, out, err = _main(capsys, "simulate", "s.toml", "--no-plots")
    assert rc == 0, err
    assert (tmp_path / "out" / "my-run-1" / "metrics.json").is_file()       # a name made safe as a folder


def test_campaign_without_out_writes_to_out_slash_the_campaign_name(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path, TWO, "two.toml")
    rc, out, err = _main(capsys, "campaign", "two.toml", "--workers", "0", "--no-progress")
    assert rc == 0, err
    assert len(read_table(tmp_path / "out" / "two" / "results.csv")) == 2


def test_every_example_with_an_out_defaults_to_out_slash_its_name():
    for path in sorted((ROOT / "examples").glob("*.py")):
        text = path.read_text()
        m = re.search(r'add_argument\("--out", default="([^"]+)"', text)
        if m:
            assert re.fullmatch(r"out/[a-z0-9-]+", m.group(1)), (path.name, m.group(1))


# ----------------------------------------------------------------------------- item 26
@pytest.mark.slow
def test_reproduce_paper_says_what_it_does_and_shows_a_bar(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), "--out", str(tmp_path / "p"),
                           "--controllers", "dsmc", "ctc-pd", "--duration", "0.3", "--workers", "1", "--no-plots",
                           "--no-extras"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr
    first = proc.stdout.splitlines()[0]
    assert first.startswith("loading dsmc-pin"), proc.stdout
    assert "simulations: 100%" in proc.stderr and "4/4" in proc.stderr, proc.stderr


# ----------------------------------------------------------------------------- item 27
def test_a_campaign_without_pyarrow_writes_jsonl_and_csv(tmp_path):
    """A plain install: pyarrow cannot be imported from the start (pandas then keeps its
    own string columns), as in a venv without the tables extra."""
    path = _write(tmp_path, TWO, "two.toml")
    out = tmp_path / "c"
    code = ("import sys; sys.modules['pyarrow'] = None; sys.modules['pyarrow.parquet'] = None; "
            "from dsmc_pin.cli import main; "
            f"sys.exit(main(['campaign', {str(path)!r}, '--out', {str(out)!r}, '--workers', '0', '--no-progress']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert len(read_table(out / "results.csv")) == 2 and len(read_results(out)) == 2
    assert (out / "summary.txt").is_file()
    assert not (out / "results.parquet").exists()
    assert 'results.parquet needs pyarrow: pip install "dsmc-pin[tables]"' in proc.stdout, proc.stdout


def test_pandas_is_a_core_dependency_and_pyarrow_the_tables_extra():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = [re.split(r"[<>=;\[ ]", d)[0] for d in meta["dependencies"]]
    assert "pandas" in core and "pyarrow" not in core
    assert any(d.startswith("pyarrow") for d in meta["optional-dependencies"]["tables"])


# ----------------------------------------------------------------------------- item 28
def test_the_docs_install_what_the_readme_installs():
    readme = (ROOT / "README.md").read_text()
    index = (ROOT / "docs" / "index.md").read_text()
    assert '.[test,docs]' in readme and '".[test,docs]"' in index and '".[test]"' not in index
    # the full suite's time is quoted, the same in both (CI's fresh-clone run: 24 min)
    quoted = {re.search(r"about (\d+) minutes on a 2-core machine", t).group(1) for t in (readme, index)}
    assert len(quoted) == 1, quoted


# ----------------------------------------------------------------------------- item 29
def _installed_copy(site: Path) -> Path:
    """The package as a wheel installs it (dsmc_pin/ with the URDFs as dsmc_pin/urdf_data/)."""
    import dsmc_pin

    shutil.copytree(Path(dsmc_pin.__file__).parent, site / "dsmc_pin",
                    ignore=shutil.ignore_patterns("__pycache__"))
    if not (site / "dsmc_pin" / "urdf_data").is_dir():     # a source tree (an installed wheel has it)
        shutil.copytree(ROOT / "urdf", site / "dsmc_pin" / "urdf_data", ignore=shutil.ignore_patterns("__pycache__"))
    return site


@pytest.mark.slow
def test_python_m_pytest_from_the_root_tests_the_installed_package(tmp_path):
    """``python -m pytest`` puts the current folder first on sys.path: from the root the
    source tree shadowed a (non-editable) installed package.  Here the installed package
    is a copy on PYTHONPATH, and ``-S`` keeps this venv's editable finder out."""
    import numpy
    import pinocchio

    site = _installed_copy(tmp_path / "site")
    deps = {str(Path(numpy.__file__).parents[1]), str(Path(pinocchio.__file__).parents[1])}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), *sorted(deps)]),
           "PYTHONDONTWRITEBYTECODE": "1"}
    test = "tests/test_arm_dynamics.py::test_bundled_urdf_is_read_with_importlib_resources"
    for cwd in (ROOT, tmp_path):
        arg = test if cwd == ROOT else str(ROOT / test)
        proc = subprocess.run([sys.executable, "-S", "-m", "pytest", "-q", "-p", "no:cacheprovider", arg],
                              cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (cwd, proc.stdout[-3000:], proc.stderr[-2000:])


# ----------------------------------------------------------------------------- item 30
def test_list_describes_every_controller_scenario_arm_and_campaign(capsys, monkeypatch):
    from dsmc_pin.controllers import CONTROLLERS
    from dsmc_pin.scenarios import BUILTIN_SCENARIOS

    monkeypatch.chdir(ROOT)
    rc, out, err = _main(capsys, "list")
    assert rc == 0, err
    lines = out.splitlines()

    def line_of(name):
        found = [x for x in lines if re.match(rf"\s+{re.escape(name)}\s{{2,}}\S", x)]
        assert len(found) == 1, (name, out)
        return found[0]

    for name in CONTROLLERS:
        assert len(line_of(name).split(None, 1)[1]) > 15, line_of(name)
    for name in BUILTIN_SCENARIOS:
        text = line_of(name)
        assert "arm " in text and "sensors " in text and "faults " in text, text
    assert "17-bit encoder" in line_of("paper-realistic") and "ideal" in line_of("paper-fault")
    assert "loss on joint2 at 25 s" in line_of("paper-fault") and "none" in line_of("paper-fault-free")
    assert "ur5" in line_of("ur5-fault") and "free-floating" in line_of("space-paper-fault")
    for kind in ("paper", "urdf", "example-robot-data"):
        line_of(kind)
    for f in (ROOT / "campaigns").glob("*.toml"):
        assert "scenarios" in line_of(f"campaigns/{f.name}")


# ----------------------------------------------------------------------------- extensibility
def test_a_subcommand_is_registered_by_a_module_add_parser(monkeypatch, capsys):
    import types

    mod = types.ModuleType("dsmc_pin_fake_command")

    def add_parser(subparsers):
        p = subparsers.add_parser("fake-command", help="a command added by another module")
        p.set_defaults(func=lambda args: 7)

    mod.add_parser = add_parser
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", (*cli.SUBCOMMAND_MODULES, mod.__name__))
    assert cli.main(["fake-command"]) == 7


def test_a_result_holding_python_objects_is_an_output_error_and_writes_nothing(tmp_path):
    """A user controller's estimate of dtype object cannot go into a pickle-free .npz:
    OutputError names the array, and neither the file nor a temporary one is left."""
    from dsmc_pin.errors import OutputError
    from dsmc_pin.scenarios import builtin_scenario

    res = builtin_scenario("paper-fault-free", duration=0.05, dt=0.002).run()
    res.estimates["mine"] = np.array([{"k": 1}] * len(res.t), dtype=object)
    with pytest.raises(OutputError, match="'est_mine'.*dtype object"):
        res.save(tmp_path / "r.npz")
    assert list(tmp_path.iterdir()) == []
