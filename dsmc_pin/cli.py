"""The dsmc-pin command: simulate, replay, campaign, tune, list.

Exit codes: 0 success, 1 a simulation diverged (the result is still written),
2 bad input (the message names the value and what is allowed).

Output folders: every command that writes a folder takes ``--out DIR`` and defaults to
``out/<name>`` (the scenario's or the campaign's name), as the examples do.

Subcommands: ``simulate``, ``replay`` and ``list`` are defined here; every module named
in :data:`SUBCOMMAND_MODULES` adds its own with an ``add_parser(subparsers)`` function
(``subparsers.add_parser(...)``, its options, and ``set_defaults(func=run)`` where
``run(args)`` returns the exit code), as :mod:`dsmc_pin.campaigns.cli` does.  Such a
module is imported when the parser is built: it keeps its heavy imports inside ``run``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import gc
import importlib
import json
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from . import blas
from .errors import DsmcError, ModelFileError, OutputError
from .paths import default_out

__all__ = ["main", "build_parser", "output_lock", "joint_units", "default_out", "SUBCOMMAND_MODULES"]

#: Modules that add a subcommand with ``add_parser(subparsers)`` (in this order, after
#: ``simulate`` and ``replay``, before ``list``).
SUBCOMMAND_MODULES: tuple[str, ...] = ("dsmc_pin.campaigns.cli", "dsmc_pin.campaigns.tune")

#: What ``dsmc-pin simulate`` writes into its ``--out`` (a campaign folder holds
#: :data:`dsmc_pin.campaigns.store.CAMPAIGN_MARKERS` instead).
SIMULATE_OUTPUTS = ("result.npz", "metrics.json", "plots")

#: A single run shows a progress bar once it has taken longer than this (s).
PROGRESS_AFTER_S = 5.0


def joint_units(arm) -> list[str]:
    """The unit of each joint's position, in the order of ``arm.joint_names``: ``"m"`` for a
    prismatic joint, ``"rad"`` for every other (revolute, continuous).

    Uses ``arm.joint_units`` when the arm provides it; otherwise reads Pinocchio's joint
    model: ``JointModelPX`` / ``PY`` / ``PZ`` and ``JointModelPrismaticUnaligned`` are
    prismatic.  Velocity units follow (m/s, rad/s), and a joint's effort is a force (N)
    on a prismatic joint, a torque (N·m) otherwise: see :func:`effort_unit`.
    """
    given = getattr(arm, "joint_units", None)
    if given is not None:
        return [str(u) for u in given]
    model = arm.model
    units = []
    for name in arm.joint_names:
        kind = model.joints[model.getJointId(name)].shortname().removeprefix("JointModel")
        units.append("m" if kind in ("PX", "PY", "PZ") or kind.startswith("Prismatic") else "rad")
    return units


def effort_unit(unit: str) -> str:
    """The effort's unit on a joint whose position is in ``unit``: N on m, N·m on rad."""
    return "N" if unit == "m" else "N·m"


def _version() -> str:
    from . import __version__

    return __version__


class _VersionAction(argparse.Action):
    """``--version``: the package's version, then Pinocchio's and whether single runs
    call it through the native bridge (dsmc_pin.native; what their speed depends on)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        import pinocchio

        from . import native

        print(f"dsmc-pin {_version()}\nPinocchio {pinocchio.__version__}; native bridge: {native.STATUS}")
        parser.exit(0)


def _parse_gain(text: str):
    if "=" not in text:
        raise DsmcError(f"--gain expects NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    low = v.strip().lower()
    if low in ("true", "false"):
        return k.strip(), low == "true"
    try:
        value = json.loads(v)
    except json.JSONDecodeError:
        value = v
    return k.strip(), value


@contextlib.contextmanager
def output_lock(out: Path):
    """Hold an exclusive lock on ``<out>/.lock`` (``fcntl.flock``) for the ``with`` block.

    A second run on the same folder is refused with :class:`OutputError` instead of
    mixing its files with the first one's.  The lock is released when the block ends
    or the process exits (the operating system drops it with the descriptor); the empty
    ``.lock`` file stays (removing it would let two runs lock different inodes).
    """
    import fcntl

    path = out / ".lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise OutputError(f"cannot create the lock file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputError(f"another dsmc-pin run is writing {str(out)!r} (it holds {str(path)!r}); "
                              "wait for it to finish or choose another --out") from None
        except OSError as exc:
            raise OutputError(f"cannot lock {str(path)!r}: {exc.strerror or exc}") from None
        yield path
    finally:
        os.close(fd)


def _progress_bar(sc, enabled: bool):
    """A tqdm bar over simulated seconds and its ``progress(k, N)`` callback, or (None, None).

    The bar appears only once the run has lasted :data:`PROGRESS_AFTER_S` (tqdm's
    ``delay``), so short runs print nothing and long ones are never silent.
    """
    if not enabled:
        return None, None
    from tqdm import tqdm

    duration = sc.options().duration
    bar = tqdm(total=duration, unit="s", desc="simulated", file=sys.stderr, delay=PROGRESS_AFTER_S,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.4g}/{total:.4g} s [{elapsed}<{remaining}]")

    def progress(k: int, N: int) -> None:
        bar.update(duration * k / max(N, 1) - bar.n)

    return bar, progress


def _replace_dir(new: Path, dest: Path) -> None:
    """Put folder ``new`` at ``dest``, replacing an old ``dest`` (its old files never mix with new ones)."""
    old = None
    if dest.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{dest.name}-old.", dir=dest.parent))
        os.replace(dest, old / dest.name)
    os.replace(new, dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _scenario_from_args(args):
    """The scenario named on the command line, with the command line's overrides."""
    from .scenarios import load_scenario

    sc = load_scenario(args.scenario)
    changes: dict[str, Any] = {}
    if args.controller:
        changes["controller"] = {"name": args.controller, "gains": {}}
    for g in args.gain or []:
        k, v = _parse_gain(g)
        changes[f"controller.gains.{k}"] = v
    for key in ("duration", "dt", "control_dt", "integrator"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    if args.duration is not None and sc.spec.get("faults"):
        # A shorter run than the scenario's: its later faults cannot happen; say so and drop them.
        keep = [f for f in sc.spec["faults"] if not (isinstance(f.get("onset"), (int, float))
                                                    and f["onset"] >= args.duration)]
        for f in sc.spec["faults"]:
            if f not in keep:
                print(f"note: --duration {args.duration:g} s ends before the {f.get('type')} fault at "
                      f"{f['onset']:g} s; that fault is dropped", file=sys.stderr)
        if len(keep) != len(sc.spec["faults"]):
            changes["faults"] = keep
    return sc.with_changes(changes) if changes else sc


def _write_run(out: Path, outcome, names, no_plots: bool) -> bool:
    """Write one run's files into ``out`` (locked by the caller); True if samples were recorded.

    An older run's ``result.npz`` and ``plots/`` never stay beside the new files: the
    result is replaced or removed, the plots are written to a new folder that then
    replaces ``plots/`` (or ``plots/`` is removed with ``--no-plots``).
    """
    from .results import write_metrics_json

    result = outcome.result
    recorded = result is not None and len(result.t) > 0
    written = []
    if recorded:
        written.append(result.save(out / "result.npz"))
    else:
        with contextlib.suppress(FileNotFoundError):
            (out / "result.npz").unlink()
    written.append(write_metrics_json(out / "metrics.json", outcome.metrics, names))
    print("wrote " + " and ".join(str(p) for p in written)
          + ("" if recorded else " (record_every = 0: nothing recorded, no result.npz or plots)"))
    plots = out / "plots"
    if recorded and not no_plots:
        tmp = Path(tempfile.mkdtemp(prefix=".plots-new.", dir=out))
        from .atomic import with_umask

        os.chmod(tmp, with_umask(0o777))      # mkdtemp makes 0700; plots/ is a folder like any other
        try:
            paths = result.plot(tmp)
            _replace_dir(tmp, plots)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        print(f"wrote {len(paths)} plots to {plots}")
    elif plots.exists():
        shutil.rmtree(plots, ignore_errors=True)
    return recorded


def _refuse_campaign_folder(out: Path) -> None:
    """A campaign's folder is not a run's: simulate would replace its plots/ and mix files."""
    from .campaigns.store import CAMPAIGN_MARKERS

    found = [name for name in CAMPAIGN_MARKERS if (out / name).exists()]
    if found:
        raise OutputError(f"--out {str(out)!r} holds a campaign ({', '.join(found)}: written by `dsmc-pin campaign`); "
                          f"simulate writes {', '.join(SIMULATE_OUTPUTS)}/ and would replace the campaign's "
                          f"plots/: choose another --out, e.g. {str(out / 'run')!r}")


def _diagnosis_warning(sc, metrics: dict) -> str | None:
    """The warning for a ``[diagnosis]`` that did not run (the controller gives no residual)."""
    said = metrics.get("diagnosis")
    table = sc.spec.get("diagnosis")
    if not (isinstance(said, str) and said.startswith("not run: ") and isinstance(table, dict)
            and table.get("enabled", True)):
        return None
    return (f"[diagnosis] is enabled, but {said.removeprefix('not run: ')}: this run had no fault diagnosis "
            "and no accommodation (metrics.json says diagnosis: not run); the DSMC (dsmc, dsmc-noadapt) gives one")


def _applied_max(outcome, opts) -> list | str:
    """Per joint max |applied torque| (the metrics' ``max_abs_applied_torque``: after the
    actuators and the faults, every period), or why there is none."""
    peak = outcome.metrics.get("max_abs_applied_torque")
    return peak if peak is not None else "n/a"


def cmd_simulate(args) -> int:
    from .atomic import check_output_dir
    from .paths import check_path_length

    if args.out is not None:
        check_path_length(args.out, "--out", OutputError)     # before the (slower) scenario
    sc = _scenario_from_args(args)
    sc.check_resources()                       # before touching the output folder
    out = check_output_dir(args.out if args.out is not None else default_out(sc.name))
    _refuse_campaign_folder(out)
    with output_lock(out):
        opts = sc.options()
        ctrl = sc.spec.get("controller", {}).get("name", "dsmc")
        print(f"simulating {sc.name!r} with {ctrl!r} for {opts.duration:g} s (dt = {opts.dt:g} s) ...", flush=True)
        bar, progress = _progress_bar(sc, not args.no_progress)
        try:
            outcome = sc.run_outcome(progress=progress)
        finally:
            if bar is not None:
                bar.close()
        plant = sc.plant()
        names = list(plant.joint_names)
        recorded = _write_run(out, outcome, names, args.no_plots)
        warning = _diagnosis_warning(sc, outcome.metrics)
        if warning:
            print(f"dsmc-pin: warning: {warning}", file=sys.stderr)
        applied = _applied_max(outcome, opts)
        applied_note = ""
        print(_summary(outcome.metrics, names, steady_from=opts.metrics.steady_from, units=joint_units(plant),
                       applied=applied, applied_note=applied_note))
        if args.view and not recorded:
            print("--view: nothing to replay (record_every = 0 recorded no samples)", file=sys.stderr)
        elif args.view:
            from . import viz

            _live(viz, outcome.result, args)
    if outcome.diverged:
        print(f"DIVERGED at t = {outcome.diverged_time} s: {outcome.diverged_reason}", file=sys.stderr)
        return 1
    return 0


def _fmt(xs, spec: str = ".3g") -> str:
    """A per-joint list (None entries and a None list as n/a)."""
    if xs is None:
        return "n/a"
    if not isinstance(xs, (list, tuple)):
        xs = [xs]
    return "[" + ", ".join("n/a" if x is None else format(x, spec) for x in xs) + "]"


def _fmt_units(xs, units: list[str], spec: str = ".3g") -> str:
    """A per-joint list with its units: ``[a, b] rad`` when every joint has the same unit,
    ``[a rad, b m]`` when they differ."""
    if xs is None:
        return "n/a"
    if not isinstance(xs, (list, tuple)):
        xs = [xs]
    if len(set(units)) <= 1 or len(units) != len(xs):
        return f"{_fmt(xs, spec)} {units[0] if units else 'rad'}"
    return "[" + ", ".join("n/a" if x is None else f"{x:{spec}} {u}" for x, u in zip(xs, units, strict=True)) + "]"


def _summary(m: dict, joint_names=None, steady_from: float = 2.0, units: list[str] | None = None,
             applied: list | str | None = None, applied_note: str = "") -> str:
    """The metrics as the lines printed after a run; every value may be null.

    ``units``: each joint's position unit (:func:`joint_units`; default rad), which sets
    the units of errors (rad or m), efforts (N·m or N) and their rates.  ``applied``:
    per joint max |applied torque| (printed beside the commanded ``max_abs_torque``), or
    a text saying why there is none.
    """
    def g(key, spec=".3g", unit=""):
        v = m.get(key)
        if v is None:
            return "n/a"
        return (f"{v:{spec}}" if isinstance(v, (int, float)) else str(v)) + unit

    names = list(joint_names or [])
    pos = list(units) if units else ["rad"] * max(len(names), 1)
    effort = [effort_unit(u) for u in pos]
    rate = [f"{e}/s" for e in effort]
    steady = m.get("steady_max_error")
    lines = [f"  joints             {', '.join(names)}" if names else None,
             f"  rms error          {_fmt_units(m.get('rms_error'), pos)}",
             "  steady max error   " + (f"{_fmt_units(steady, pos)} (from {steady_from:g} s to the first fault)"
                                         if steady is not None else
                                         f"n/a (the window from {steady_from:g} s to the first fault is empty)"),
             f"  max |u| commanded  {_fmt_units(m.get('max_abs_torque'), effort)}",
             None if applied is None else
             f"  max |u| applied    {applied if isinstance(applied, str) else _fmt_units(applied, effort)}"
             f"{applied_note}",
             f"  torque TV          {_fmt_units(m.get('torque_total_variation'), rate)}"]
    for f in m.get("faults") or []:
        j = f.get("joint")
        known = isinstance(j, int) and 0 <= j < len(names)
        who = f.get("joint_name") or (names[j] if known else f"joint index {j}")
        unit = pos[j] if isinstance(j, int) and 0 <= j < len(pos) else pos[0]
        pk = "n/a" if f.get("peak_error") is None else f"{f['peak_error']:.3g} {unit}"
        rec = "never" if f.get("recovery_time") is None else f"{f['recovery_time']:.3g} s"
        if f.get("peak_error") is None:
            rec = "n/a (the run ended before the onset)"
        onset = f.get("onset")
        lines.append(f"  fault {f.get('type')} on {who} at {'?' if onset is None else format(onset, 'g')} s: "
                     f"peak {pk}, recovery {rec}")
    if m.get("k_hat_final") is not None:
        lines.append(f"  k_hat final        {_fmt(m['k_hat_final'])}")
    if m.get("k_hat_held") and any(h != "estimated" for h in m["k_hat_held"]):
        lines.append("  k_hat              " + ", ".join(m["k_hat_held"]))
    div = m.get("diverged")
    lines.append(f"  diverged           {div}" + (f" at {g('diverged_time')} s ({m.get('diverged_reason')})"
                                                   if div else ""))
    lines.append(f"  wall time          {g('wall_time_s')} s for {g('steps', 'd')} plant steps")
    return "\n".join(x for x in lines if x is not None)


def _wait_for_stop(prompt: str) -> None:
    """Block until the user is done: Enter on a terminal, else SIGINT or SIGTERM.

    Without a terminal on stdin (background job, nohup, CI) ``input()`` would fail at
    once with EOFError; the viewer then stays up until the process is signalled.
    """
    stdin = sys.stdin
    if stdin is not None and not stdin.closed and stdin.isatty():
        with contextlib.suppress(EOFError):
            input(prompt + "; press Enter to stop ... ")
        return
    stop = threading.Event()
    handled = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda signum, frame: stop.set()) for s in handled}
    print(f"{prompt}; stdin is not a terminal: serving until SIGINT or SIGTERM (kill -TERM {os.getpid()})",
          flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _live(viz, result, args, arm=None):
    """Stream to meshcat; a server we started is stopped when the command ends."""
    vis = viz.replay_live(result, zmq_url=args.zmq_url, fps=getattr(args, "fps", 30.0), arm=arm,
                          open_browser=False)
    server = getattr(getattr(vis, "window", None), "server", None)
    try:
        if not args.no_wait:
            _wait_for_stop("replay streamed to the meshcat viewer (URL above)")
    finally:
        if server is not None and hasattr(server, "close"):
            server.close()


def html_path(given: str) -> Path:
    """Where ``--html GIVEN`` writes: a name ending in ``.html`` or ``.htm`` (any case) as
    given; a folder (an existing one, or a name ending in ``/``) gets ``replay.html``
    inside it; any other name gets ``.html`` appended (``out`` -> ``out.html``,
    ``run.v2`` -> ``run.v2.html``)."""
    from .paths import check_path_length

    raw = os.fspath(given)
    if not raw.strip():
        raise OutputError("--html must name a file, got an empty path")
    p = check_path_length(raw, "--html", OutputError)
    if raw.endswith(("/", os.sep)) or p.is_dir():
        p = p / "replay.html"
    elif p.suffix.lower() not in (".html", ".htm"):
        p = p.with_name(p.name + ".html")
    return check_path_length(p, "--html", OutputError)


def cmd_replay(args) -> int:
    from . import viz
    from .results import load_result

    if not args.html and not args.live:
        raise DsmcError("replay needs --html FILE and/or --live")
    html = html_path(args.html) if args.html else None     # before the (slow) reading of the results
    urdf = None
    if args.urdf:
        from .paths import check_input_file

        urdf = check_input_file(args.urdf, "--urdf", ModelFileError, "a URDF file")
    results = [load_result(p) for p in args.result]
    arm = None
    if urdf is not None:
        from .arm import Arm

        arm = Arm.from_urdf(urdf)
    if args.label and len(args.label) != len(results):
        raise DsmcError(f"--label given {len(args.label)} times for {len(results)} results")
    if args.live and len(results) > 1:
        raise DsmcError("--live replays one result; use --html for side-by-side replays")
    if html is not None:
        what = results[0] if len(results) == 1 else results
        kw = {"labels": args.label} if args.label else {}
        path = viz.export_html(what, html, fps=args.fps, arm=arm, **kw)
        print(f"wrote {path} ({Path(path).stat().st_size / 1e6:.2f} MB)")
    if args.live:
        _live(viz, results[0], args, arm)
    return 0


def _first_line(doc: str | None) -> str:
    """A docstring's first sentence, without its pointers to the module doc."""
    line = (doc or "").strip().split("\n\n")[0].replace("\n", " ")
    line = re.sub(r"\s*\((see )?(the )?module doc\)", "", line).strip()
    return line.rstrip(".")


def _controller_line(factory) -> str:
    from .controllers.registry import Preset

    if isinstance(factory, Preset):
        doc = factory.doc or ", ".join(f"{k} = {v!r}" for k, v in factory.defaults.items())
        return f"{factory.base.__name__} preset: {_first_line(doc)}"
    return f"{factory.__name__}: {_first_line(factory.__doc__)}"


def _paper_joint_names() -> list[str]:
    """The bundled two-link arm's joint names (its URDF read by Pinocchio, without building an Arm)."""
    import pinocchio

    from .urdf import paper_urdf_path

    model = pinocchio.buildModelFromUrdf(str(paper_urdf_path()))
    return [model.names[j] for j in range(1, model.njoints)]


def _scenario_facts(spec: dict, paper_names: list[str]) -> str:
    """A built-in scenario's arm, sensors, faults, controller and length, in one line."""
    from .scenarios import REALISTIC_SENSORS

    arm = spec.get("arm", {})
    kind = arm.get("kind", "paper")
    where = {"paper": "paper two-link", "example-robot-data": f"example-robot-data {arm.get('name')}",
             "urdf": f"URDF {arm.get('name')}"}.get(kind, kind)
    if arm.get("base") == "free-floating":
        where += f" on a {arm.get('base_mass', '?'):g} kg free-floating base"
    sensors = spec.get("sensors")
    if sensors == REALISTIC_SENSORS:
        cpr = sensors["counts_per_rev"]
        bits = int(cpr).bit_length() - 1 if isinstance(cpr, int) and cpr & (cpr - 1) == 0 else None
        sense = (f"{bits}-bit encoder" if bits else f"{cpr} counts/rev") + \
            f", {sensors['q_std']:g} rad noise, {sensors['velocity']} velocity, {sensors['latency']} period latency"
    elif sensors or spec.get("sensor_noise"):
        sense = "noisy (see the scenario)"
    else:
        sense = "ideal"
    if spec.get("actuators", {}).get("limit") == "urdf":
        sense += "; torque limits from the URDF"
    faults = []
    for f in spec.get("faults", []):
        j = f.get("joint")
        who = paper_names[j] if kind == "paper" and isinstance(j, int) and 0 <= j < len(paper_names) else \
            (j if isinstance(j, str) else f"joint index {j}")
        what = f"{f.get('type')} on {who} at {f.get('onset'):g} s"
        if "factor" in f:
            what += f" (k = {f['factor']:g})"
        elif "torque" in f:
            what += f" ({f['torque']:g} N·m)"
        elif "bias" in f:
            what += f" ({f['bias']:+g} N·m)"
        faults.append(what)
    diag = spec.get("diagnosis")
    extra = "; diagnosed and accommodated" if isinstance(diag, dict) and diag.get("enabled") else ""
    controller = spec.get("controller", {}).get("name", "dsmc")
    return (f"arm {where}; sensors {sense}; faults {', '.join(faults) or 'none'}{extra}; "
            f"controller {controller}, {spec.get('duration'):g} s at dt = {spec.get('dt'):g} s")


def _campaign_files() -> list[Path]:
    """Campaign files to list: ``campaigns/*.toml`` here, else in the checkout the package
    runs from (an installed wheel has none)."""
    here = Path("campaigns")
    if here.is_dir():
        return sorted(here.glob("*.toml"))
    checkout = Path(__file__).resolve().parent.parent / "campaigns"
    return sorted(checkout.glob("*.toml")) if checkout.is_dir() else []


def _campaign_line(path: Path) -> str:
    from .campaigns.spec import load_campaign

    try:
        count = f"{load_campaign(path).count} scenarios"
    except DsmcError as exc:
        return f"cannot be read: {exc}"
    comment: list[str] = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.startswith("#") or not line.strip("# "):
            if comment:
                break
            continue
        comment.append(line.strip("# ").strip())
    about = " ".join(comment)
    about = re.split(r"(?<=\.)\s", about)[0].rstrip(".:") if about else ""
    if len(about) > 100:
        about = about[:97].rstrip() + "..."
    return f"{count}" + (f": {about}" if about else "")


def _table(rows: list[tuple[str, str]]) -> list[str]:
    width = max(len(name) for name, _ in rows) + 2
    return [f"  {name.ljust(width)}{text}" for name, text in rows]


def cmd_list(args) -> int:
    """Controllers, built-in scenarios, arms and campaign files, one line each."""
    from .arm_loading import example_robot_names
    from .controllers import CONTROLLERS
    from .scenarios import BUILTIN_DESCRIPTIONS, BUILTIN_SCENARIOS

    out = ["controllers (--controller NAME, [controller] name = NAME):"]
    out += _table([(name, _controller_line(CONTROLLERS[name])) for name in sorted(CONTROLLERS)])
    paper_names = _paper_joint_names()
    out.append("built-in scenarios (dsmc-pin simulate NAME):")
    out += _table([(name, f"{BUILTIN_DESCRIPTIONS.get(name, name)}: "
                          f"{_scenario_facts(BUILTIN_SCENARIOS[name](), paper_names)}")
                   for name in sorted(BUILTIN_SCENARIOS)])
    robots = example_robot_names()
    arms = [r for r in ("ur5", "ur10", "panda", "xarm7", "kinova", "z1", "so100", "bravo7_no_ee") if r in robots]
    out.append("arms ([arm] kind = KIND in a scenario file):")
    out += _table([("paper", f"the paper's two-link arm (joints {', '.join(paper_names)}; bundled URDF); "
                             "base = \"free-floating\" puts it on a free-flying base"),
                   ("urdf", "any URDF file: name = \"path/to/arm.urdf\" (relative to the scenario file), "
                            "package_dirs for its meshes"),
                   ("example-robot-data", f"one of example-robot-data's {len(robots)} robots by name = NAME, "
                                          f"e.g. the arms {', '.join(arms)}")])
    files = _campaign_files()
    if files:
        out.append("campaign files (dsmc-pin campaign FILE):")
        cwd = Path.cwd()
        out += _table([(str(f.relative_to(cwd)) if f.is_absolute() and f.is_relative_to(cwd) else str(f),
                        _campaign_line(f)) for f in files])
    print("\n".join(out))
    return 0


def _add_simulate(sub) -> None:
    s = sub.add_parser("simulate", help="run a built-in scenario or a scenario file",
                       description="Run one scenario; write result.npz, metrics.json and plots/ to --out.")
    s.add_argument("scenario", help="a built-in name ('dsmc-pin list' shows them all, e.g. paper-fault, "
                                    "paper-realistic, space-paper-fault) or a .toml file")
    s.add_argument("--out", metavar="DIR",
                   help="output folder (result.npz, metrics.json, plots/; default out/<scenario name>); an older "
                        "run's files there are replaced; a campaign's folder is refused")
    s.add_argument("--controller", metavar="NAME", help="override the scenario's controller (see: dsmc-pin list)")
    s.add_argument("--gain", action="append", metavar="NAME=VALUE",
                   help="controller gain override, in the gain's own unit (repeatable)")
    s.add_argument("--duration", type=float, metavar="S", help="simulated time, s")
    s.add_argument("--dt", type=float, metavar="S", help="plant integration step, s")
    s.add_argument("--control-dt", dest="control_dt", type=float, metavar="S",
                   help="controller period, s (an integer multiple of dt)")
    s.add_argument("--integrator", choices=["rk4", "euler"], help="plant integrator (default: the scenario's, rk4)")
    s.add_argument("--no-plots", action="store_true", help="write no plots")
    s.add_argument("--no-progress", action="store_true", help="no progress bar on long runs")
    s.add_argument("--view", action="store_true", help="stream the replay to a meshcat viewer afterwards")
    s.add_argument("--zmq-url", metavar="URL", help="with --view: attach to a running meshcat server")
    s.add_argument("--no-wait", action="store_true",
                   help="with --view: return at once instead of waiting for Enter or a signal")
    s.set_defaults(func=cmd_simulate)


def _add_replay(sub) -> None:
    r = sub.add_parser("replay", help="replay a result in meshcat (live or as one HTML file)")
    r.add_argument("result", nargs="+", help="result.npz written by dsmc-pin simulate (several: side by side)")
    r.add_argument("--label", action="append", help="label of each result in a side-by-side replay (repeatable)")
    r.add_argument("--html", metavar="FILE",
                   help="write a self-contained HTML replay to FILE: a name ending in .html or .htm is used as "
                        "given, to any other name .html is appended (out -> out.html), and a folder (existing, "
                        "or ending in /) gets replay.html inside it")
    r.add_argument("--live", action="store_true", help="stream to a meshcat viewer (loopback server)")
    r.add_argument("--zmq-url", metavar="URL", help="attach to a running meshcat server")
    r.add_argument("--fps", type=float, default=30.0, help="animation frames per simulated second (default 30)")
    r.add_argument("--urdf", metavar="FILE", help="URDF of the arm (default: rebuilt from the result's metadata)")
    r.add_argument("--no-wait", action="store_true",
                   help="with --live: return at once instead of waiting for Enter or a signal")
    r.set_defaults(func=cmd_replay)


def _add_list(sub) -> None:
    ls = sub.add_parser("list", help="list controllers, built-in scenarios, arms and campaign files",
                        description="One line each: controllers, built-in scenarios (arm, sensors, faults), "
                                    "arm kinds, and the campaign files in ./campaigns.")
    ls.set_defaults(func=cmd_list)


def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand: simulate, replay, those of :data:`SUBCOMMAND_MODULES`
    (each module's ``add_parser(subparsers)``), then list."""
    p = argparse.ArgumentParser(
        prog="dsmc-pin", description=__doc__.splitlines()[0],
        epilog="Exit codes: 0 success, 1 a simulation diverged (its files are still written), 2 bad input. "
               "--out defaults to out/<name> (the scenario's or the campaign's).")
    p.add_argument("--version", action=_VersionAction,
                   help="show the version, Pinocchio's, and whether the native bridge is on, and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_simulate(sub)
    _add_replay(sub)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    _add_list(sub)
    return p


def main(argv=None) -> int:
    """Run the command in ``argv`` (default: the command line) and return its exit code.

    From the command line (``argv`` None: the ``dsmc-pin`` script) the objects that exist
    are frozen out of the cyclic garbage collector (:func:`gc.freeze`) when the command
    starts and when it ends, so that the collections while numba loads the compiled loop
    and the interpreter's at exit no longer walk every module's objects (at exit, a
    large share of a short run's whole process).  Nothing the command computes or
    writes depends on it.  Frozen objects are not collected at exit either, so every
    output is closed explicitly (atomic writes).  numba's BLAS probe is answered without
    importing ``scipy.linalg`` (:func:`dsmc_pin.blas.preload`), which leaves
    ``scipy.linalg.cython_blas`` unbound as an attribute in that process.  A call with
    ``argv`` (tests, scripts, notebooks) does neither: it leaves the collector and SciPy
    alone.  (dsmc_pin.jit's cache stamp hashes every module
    whose text names its decorator; this one does not, so editing it recompiles nothing.)
    """
    command_line = argv is None
    if command_line:
        gc.freeze()
        blas.preload()
    try:
        return _run(build_parser().parse_args(argv))
    finally:
        if command_line:
            gc.freeze()


def _run(args) -> int:
    try:
        return args.func(args)
    except DsmcError as exc:
        print(f"dsmc-pin: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print("dsmc-pin: error: out of memory; shorten the run, raise dt or record_every (0 records nothing)",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dsmc-pin: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        # The paths a user gives are checked first (dsmc_pin.paths); a name that is too long
        # and slipped past those checks (one inside a scenario file) still ends in one line.
        if exc.errno != errno.ENAMETOOLONG:
            raise
        print(f"dsmc-pin: error: a file or folder name is longer than the filesystem allows: "
              f"{str(exc.filename)[:60]!r}...", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
