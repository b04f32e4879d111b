"""``dsmc-pin campaign FILE --out DIR``: the command-line side of :mod:`dsmc_pin.campaigns`.

Exit codes: 0 every scenario has a row (ok, diverged or error), 2 a bad campaign file,
a changed campaign in DIR, a DIR that cannot be written (including a disk that fills
up: the finished scenarios are kept and the same command resumes), that another run
is writing or that holds a ``dsmc-pin simulate`` run (the message says what), a
missing Dask for ``--scheduler``, 130 interrupted (the finished scenarios are saved;
the same command resumes).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

__all__ = ["add_parser", "run", "workers_count"]


def _sigterm_to_interrupt(signum, frame):
    raise KeyboardInterrupt


def workers_count(text: str) -> int:
    """``--workers``: an integer >= 0 (0 runs in this process)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (0 runs in this process, N >= 1 starts N local worker "
                                         f"processes), got {n}")
    return n


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``campaign`` on the ``dsmc-pin`` parser's subparsers (see :mod:`dsmc_pin.cli`)."""
    c = subparsers.add_parser("campaign", help="run a fault campaign (TOML) locally or on a Dask cluster")
    c.add_argument("file", help="campaign .toml file")
    c.add_argument("--out", metavar="DIR",
                   help="output folder (default out/<campaign name>); resumed if it holds this campaign, refused "
                        "if it holds another one or a dsmc-pin simulate run")
    c.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler address, e.g. tcp://127.0.0.1:8786 (default: all local cores; needs the "
                        "cluster extra)")
    c.add_argument("--workers", type=workers_count, metavar="N",
                   help="local worker processes, >= 1 (default: all cores); 0 runs in this process")
    c.add_argument("--restart", action="store_true", help="discard finished results in --out and start over")
    c.add_argument("--dry-run", action="store_true", help="print the number of scenarios and stop")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=run)
    return c


def run(args) -> int:
    """Run the ``campaign`` subcommand from parsed ``args`` (see :mod:`dsmc_pin.cli`)."""
    from ..paths import default_out
    from .runner import make_chunks, run_campaign
    from .spec import load_campaign

    path = Path(args.file)
    campaign = load_campaign(path)
    if args.dry_run:
        print(f"campaign {campaign.name!r}: {campaign.describe()}")
        t0 = time.perf_counter()
        planned = campaign.scenarios()
        chunks = make_chunks(planned, campaign.chunk_size, campaign.base_dir)
        groups = len({p.group for p in planned})
        print(f"validated {len(planned)} scenarios in {time.perf_counter() - t0:.2f} s: {groups} batch groups, "
              f"{len(chunks)} chunks of at most {campaign.chunk_size}")
        for w in campaign.startup_warnings():
            print(f"dsmc-pin: warning: {w}", file=sys.stderr)
        return 0
    if args.scheduler and args.workers is not None:
        print("dsmc-pin: --workers is for local runs; the Dask cluster decides its workers", file=sys.stderr)
    out = args.out if args.out is not None else default_out(campaign.name)
    previous = None
    try:
        previous = signal.signal(signal.SIGTERM, _sigterm_to_interrupt)  # clean stop, like Ctrl-C
    except ValueError:   # not in the main thread
        pass
    try:
        result = run_campaign(campaign, out, workers=args.workers, scheduler=args.scheduler,
                              restart=args.restart, progress=not args.no_progress,
                              source_text=path.read_text(encoding="utf-8"))
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0 if result.complete else 1
