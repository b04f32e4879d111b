"""The ``dsmc-pin`` command: simulate, replay, campaign, list.

Exit codes: 0 success, 1 a simulation diverged (the result is still written),
2 bad input (the message names the value and what is allowed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import DsmcError

__all__ = ["main"]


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


def cmd_simulate(args) -> int:
    from .scenarios import load_scenario

    sc = load_scenario(args.scenario)
    changes = {}
    if args.controller:
        changes["controller"] = {"name": args.controller, "gains": {}}
    for g in args.gain or []:
        k, v = _parse_gain(g)
        changes[f"controller.gains.{k}"] = v
    for key in ("duration", "dt", "control_dt", "integrator"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    if changes:
        sc = sc.with_changes(changes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"simulating {sc.name!r} with {sc.spec.get('controller', {}).get('name', 'dsmc')!r} "
          f"for {sc.options().duration:g} s (dt = {sc.options().dt:g} s) ...", flush=True)
    result = sc.run()
    path = result.save(out / "result.npz")
    metrics = result.metrics
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(f"wrote {path} and {out / 'metrics.json'}")
    print(_summary(metrics))
    if not args.no_plots:
        paths = result.plot(out / "plots")
        print(f"wrote {len(paths)} plots to {out / 'plots'}")
    if args.view:
        from . import viz

        _live(viz, result, args)
    if result.diverged:
        print(f"DIVERGED at t = {result.meta['diverged_time']} s: {result.meta['diverged_reason']}", file=sys.stderr)
        return 1
    return 0


def _summary(m: dict) -> str:
    def fmt(xs):
        return "[" + ", ".join(f"{x:.3g}" for x in xs) + "]"

    lines = [f"  rms error          {fmt(m['rms_error'])} rad",
             f"  steady max error   {fmt(m['steady_max_error'])} rad (from 2 s to first fault)",
             f"  max |u|            {fmt(m['max_abs_torque'])} N·m",
             f"  torque TV          {fmt(m['torque_total_variation'])} N·m/s"]
    for f in m["faults"]:
        pk = "n/a" if f["peak_error"] is None else f"{f['peak_error']:.3g} rad"
        rec = "never" if f["recovery_time"] is None else f"{f['recovery_time']:.3g} s"
        lines.append(f"  fault {f['type']} joint {f['joint']} at {f['onset']:g} s: peak {pk}, recovery {rec}")
    if m.get("k_hat_final") is not None:
        lines.append(f"  k_hat final        {fmt(m['k_hat_final'])}")
    lines.append(f"  diverged           {m['diverged']}" + (f" at {m['diverged_time']} s ({m['diverged_reason']})"
                                                           if m["diverged"] else ""))
    lines.append(f"  wall time          {m['wall_time_s']:.3g} s for {m['steps']} plant steps")
    return "\n".join(lines)


def _live(viz, result, args, arm=None):
    """Stream to meshcat; a server we started is stopped when the command ends."""
    vis = viz.replay_live(result, zmq_url=args.zmq_url, fps=getattr(args, "fps", 30.0), arm=arm,
                          open_browser=False)
    server = getattr(getattr(vis, "window", None), "server", None)
    try:
        if not args.no_wait:
            input("replay streamed to the meshcat viewer; press Enter to stop ... ")
    finally:
        if server is not None and hasattr(server, "close"):
            server.close()


def cmd_replay(args) -> int:
    from . import viz
    from .results import load_result

    results = [load_result(p) for p in args.result]
    arm = None
    if args.urdf:
        from .arm import Arm

        arm = Arm.from_urdf(args.urdf)
    if not args.html and not args.live:
        raise DsmcError("replay needs --html FILE and/or --live")
    if args.label and len(args.label) != len(results):
        raise DsmcError(f"--label given {len(args.label)} times for {len(results)} results")
    if args.html:
        what = results[0] if len(results) == 1 else results
        kw = {"labels": args.label} if args.label else {}
        path = viz.export_html(what, args.html, fps=args.fps, arm=arm, **kw)
        print(f"wrote {path} ({Path(path).stat().st_size / 1e6:.2f} MB)")
    if args.live:
        if len(results) > 1:
            raise DsmcError("--live replays one result; use --html for side-by-side replays")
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
    p = argparse.ArgumentParser(prog="dsmc-pin", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="run a built-in scenario or a scenario file")
    s.add_argument("scenario", help="built-in name (paper-fault-free, paper-fault, ur5-fault) or a .toml file")
    s.add_argument("--out", required=True, help="output directory (result.npz, metrics.json, plots/)")
    s.add_argument("--controller", help="override the scenario's controller (see `dsmc-pin list`)")
    s.add_argument("--gain", action="append", help="controller gain override NAME=VALUE (repeatable)")
    s.add_argument("--duration", type=float)
    s.add_argument("--dt", type=float)
    s.add_argument("--control-dt", dest="control_dt", type=float)
    s.add_argument("--integrator", choices=["rk4", "euler"])
    s.add_argument("--no-plots", action="store_true")
    s.add_argument("--view", action="store_true", help="stream the replay to a meshcat viewer afterwards")
    s.add_argument("--zmq-url", help="attach to a running meshcat server instead of starting one")
    s.add_argument("--no-wait", action="store_true", help="with --view: do not wait for Enter")
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("replay", help="replay a result in meshcat (live or as one HTML file)")
    r.add_argument("result", nargs="+", help="result.npz written by `dsmc-pin simulate` (several: side by side)")
    r.add_argument("--label", action="append", help="label of each result in a side-by-side replay")
    r.add_argument("--html", help="write a self-contained HTML replay to this file")
    r.add_argument("--live", action="store_true", help="stream to a meshcat viewer (loopback server)")
    r.add_argument("--zmq-url", help="attach to a running meshcat server")
    r.add_argument("--fps", type=float, default=30.0, help="animation frames per simulated second")
    r.add_argument("--urdf", help="URDF of the arm (default: rebuilt from the result's metadata)")
    r.add_argument("--no-wait", action="store_true")
    r.set_defaults(func=cmd_replay)

    c = sub.add_parser("campaign", help="run a fault campaign (TOML) locally or on a Dask cluster")
    c.add_argument("file", help="campaign .toml file")
    c.add_argument("--out", required=True, help="output directory (resumed if it exists)")
    c.add_argument("--scheduler", help="Dask scheduler address (default: all local cores)")
    c.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    c.add_argument("--restart", action="store_true", help="discard finished results in --out and start over")
    c.add_argument("--dry-run", action="store_true", help="print the number of scenarios and stop")
    c.add_argument("--no-progress", action="store_true")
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
    except KeyboardInterrupt:
        print("dsmc-pin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
