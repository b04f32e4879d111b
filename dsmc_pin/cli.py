"""The dsmc-pin command: simulate, replay, campaign, list.

Exit codes: 0 success, 1 a simulation diverged (the result is still written),
2 bad input (the message names the value and what is allowed).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from .errors import DsmcError, OutputError

__all__ = ["main", "build_parser", "output_lock"]

#: A single run shows a progress bar once it has taken longer than this (s).
PROGRESS_AFTER_S = 5.0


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
    or the process exits (the kernel drops it with the descriptor); the empty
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
        try:
            paths = result.plot(tmp)
            _replace_dir(tmp, plots)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        print(f"wrote {len(paths)} plots to {plots}")
    elif plots.exists():
        shutil.rmtree(plots, ignore_errors=True)
    return recorded


def cmd_simulate(args) -> int:
    from .atomic import check_output_dir

    sc = _scenario_from_args(args)
    sc.check_resources()                       # before touching the output folder
    out = check_output_dir(args.out)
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
        names = list(sc.plant().joint_names)
        recorded = _write_run(out, outcome, names, args.no_plots)
        print(_summary(outcome.metrics, names, steady_from=opts.metrics.steady_from))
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


def _summary(m: dict, joint_names=None, steady_from: float = 2.0) -> str:
    """The metrics as the lines printed after a run; every value may be null."""
    def g(key, spec=".3g", unit=""):
        v = m.get(key)
        if v is None:
            return "n/a"
        return (f"{v:{spec}}" if isinstance(v, (int, float)) else str(v)) + unit

    names = list(joint_names or [])
    steady = m.get("steady_max_error")
    lines = [f"  joints             {', '.join(names)}" if names else None,
             f"  rms error          {_fmt(m.get('rms_error'))} rad",
             f"  steady max error   {_fmt(steady)}" + (f" rad (from {steady_from:g} s to the first fault)"
                                                       if steady is not None else
                                                       f" (the window from {steady_from:g} s to the first fault "
                                                       "is empty)"),
             f"  max |u|            {_fmt(m.get('max_abs_torque'))} N·m",
             f"  torque TV          {_fmt(m.get('torque_total_variation'))} N·m/s"]
    for f in m.get("faults") or []:
        j = f.get("joint")
        who = f.get("joint_name") or (names[j] if isinstance(j, int) and 0 <= j < len(names) else f"joint index {j}")
        pk = "n/a" if f.get("peak_error") is None else f"{f['peak_error']:.3g} rad"
        rec = "never" if f.get("recovery_time") is None else f"{f['recovery_time']:.3g} s"
        if f.get("peak_error") is None:
            rec = "n/a (the run ended before the onset)"
        onset = f.get("onset")
        lines.append(f"  fault {f.get('type')} on {who} at {'?' if onset is None else format(onset, 'g')} s: "
                     f"peak {pk}, recovery {rec}")
    if m.get("k_hat_final") is not None:
        lines.append(f"  k_hat final        {_fmt(m['k_hat_final'])}")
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


def cmd_replay(args) -> int:
    from . import viz
    from .results import load_result

    if not args.html and not args.live:
        raise DsmcError("replay needs --html FILE and/or --live")
    results = [load_result(p) for p in args.result]
    arm = None
    if args.urdf:
        from .arm import Arm

        arm = Arm.from_urdf(args.urdf)
    if args.label and len(args.label) != len(results):
        raise DsmcError(f"--label given {len(args.label)} times for {len(results)} results")
    if args.live and len(results) > 1:
        raise DsmcError("--live replays one result; use --html for side-by-side replays")
    if args.html:
        what = results[0] if len(results) == 1 else results
        kw = {"labels": args.label} if args.label else {}
        path = viz.export_html(what, args.html, fps=args.fps, arm=arm, **kw)
        print(f"wrote {path} ({Path(path).stat().st_size / 1e6:.2f} MB)")
    if args.live:
        _live(viz, results[0], args, arm)
    return 0


def cmd_campaign(args) -> int:
    from .campaigns import cli as campaign_cli

    return campaign_cli.run(args)


def cmd_list(args) -> int:
    from .controllers import CONTROLLERS
    from .scenarios import BUILTIN_SCENARIOS

    print("built-in scenarios:", ", ".join(sorted(BUILTIN_SCENARIOS)))
    print("controllers:", ", ".join(sorted(CONTROLLERS)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dsmc-pin", description=__doc__.splitlines()[0],
        epilog="Exit codes: 0 success, 1 a simulation diverged (its files are still written), 2 bad input.")
    p.add_argument("--version", action=_VersionAction,
                   help="show the version, Pinocchio's, and whether the native bridge is on, and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="run a built-in scenario or a scenario file",
                       description="Run one scenario; write result.npz, metrics.json and plots/ to --out.")
    s.add_argument("scenario", help="a built-in name ('dsmc-pin list' shows them all, e.g. paper-fault, "
                                    "paper-realistic, space-paper-fault) or a .toml file")
    s.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (result.npz, metrics.json, plots/); an older run's files there are replaced")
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

    r = sub.add_parser("replay", help="replay a result in meshcat (live or as one HTML file)")
    r.add_argument("result", nargs="+", help="result.npz written by dsmc-pin simulate (several: side by side)")
    r.add_argument("--label", action="append", help="label of each result in a side-by-side replay (repeatable)")
    r.add_argument("--html", metavar="FILE", help="write a self-contained HTML replay to this file")
    r.add_argument("--live", action="store_true", help="stream to a meshcat viewer (loopback server)")
    r.add_argument("--zmq-url", metavar="URL", help="attach to a running meshcat server")
    r.add_argument("--fps", type=float, default=30.0, help="animation frames per simulated second (default 30)")
    r.add_argument("--urdf", metavar="FILE", help="URDF of the arm (default: rebuilt from the result's metadata)")
    r.add_argument("--no-wait", action="store_true",
                   help="with --live: return at once instead of waiting for Enter or a signal")
    r.set_defaults(func=cmd_replay)

    c = sub.add_parser("campaign", help="run a fault campaign (TOML) locally or on a Dask cluster")
    c.add_argument("file", help="campaign .toml file")
    c.add_argument("--out", required=True, metavar="DIR", help="output folder (resumed if it exists)")
    c.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (default: all local cores)")
    c.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    c.add_argument("--restart", action="store_true", help="discard finished results in --out and start over")
    c.add_argument("--dry-run", action="store_true", help="print the number of scenarios and stop")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_campaign)

    ls = sub.add_parser("list", help="list built-in scenarios and controllers")
    ls.set_defaults(func=cmd_list)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
