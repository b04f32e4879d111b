"""``dsmc-pin campaign FILE --out DIR``: the command-line side of :mod:`dsmc_pin.campaigns`.

Exit codes: 0 every scenario has a row (ok, diverged or error), 2 a bad campaign file,
a changed campaign in DIR, a DIR that cannot be written or that another run is writing
(the message says what), 130 interrupted (the finished scenarios are saved; the same
command resumes).
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

__all__ = ["run"]


def _sigterm_to_interrupt(signum, frame):
    raise KeyboardInterrupt


def run(args) -> int:
    """Run the ``campaign`` subcommand from parsed ``args`` (see :mod:`dsmc_pin.cli`)."""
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
    previous = None
    try:
        previous = signal.signal(signal.SIGTERM, _sigterm_to_interrupt)  # clean stop, like Ctrl-C
    except ValueError:   # not in the main thread
        pass
    try:
        result = run_campaign(campaign, args.out, workers=args.workers, scheduler=args.scheduler,
                              restart=args.restart, progress=not args.no_progress,
                              source_text=path.read_text(encoding="utf-8"))
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0 if result.complete else 1
