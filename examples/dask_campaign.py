"""A fault campaign on a local Dask cluster: 4 scenarios of 2 s, then their table.

The campaign varies a loss of effectiveness (k = 0.3 or 0.6 from 0.5 s) over both joints
of the paper's arm, 2 × 2 = 4 scenarios.  ``run_campaign(..., client=client)`` sends its
batched chunks to any ``distributed.Client``; here the cluster is a
``LocalCluster(n_workers=1, processes=False, host="127.0.0.1")`` started by this script
(one worker thread in this process; scheduler and worker listen on the loopback
interface only); ``processes=True``
gives the worker its own process (then run the script as a file, as here).  For a real
cluster pass the scheduler's address instead: ``run_campaign(camp, out,
scheduler="tcp://10.0.0.5:8786")`` or ``dsmc-pin campaign FILE --scheduler ADDRESS``
(docs/campaigns.md: TLS, private networks).

Writes the campaign folder (``results.jsonl``, ``results.csv``, ``results.parquet``,
``summary.txt``, ...) into ``--out`` (default ``out/dask-campaign``); a second run with
the same ``--out`` resumes and has nothing to do.  Needs the ``cluster`` extra (Dask:
``pip install "dsmc-pin[cluster]"``; without it the script says so and exits 2);
``results.parquet`` needs the ``tables`` extra (pyarrow), the rest does not.

    python examples/dask_campaign.py --out out/dask-campaign
"""

from __future__ import annotations

import argparse
import sys

from dsmc_pin.campaigns import Campaign, read_table, run_campaign


def make_campaign() -> Campaign:
    """The base scenario (the paper's arm, reference and disturbance, no fault) shortened
    to 2 s at dt = 2 ms, and the varied fault at 0.5 s: 2 joints × 2 factors (the strict
    verdict judges the final second, [1, 2) s, after the fault's transient)."""
    # Started on the reference, q(0) = q_d(0) = (1, 0) rad and q̇(0) = q̇_d(0) = (0, π) rad/s,
    # so that the fault, not the paper's start-up error of 0.5 rad, makes the peak error.
    return Campaign({"scenario": "paper-fault-free", "duration": 2.0, "dt": 0.002,
                     "q0": [1.0, 0.0], "v0": [0.0, 3.141592653589793],
                     "metrics": {"steady_from": 0.3}},       # a short run: steady window from 0.3 s
                    fault={"type": "loss", "joint": [0, 1], "onset": 0.5, "factor": [0.3, 0.6]},
                    seed=1, name="dask-example")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/dask-campaign", help="campaign folder (default out/dask-campaign)")
    parser.add_argument("--processes", action="store_true", help="run the Dask worker in its own process")
    args = parser.parse_args(argv)

    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:
        print(f"dask_campaign.py: error: this example needs Dask ({exc}); install it with "
              'pip install "dsmc-pin[cluster]"', file=sys.stderr)
        raise SystemExit(2) from None

    campaign = make_campaign()
    print(f"{campaign.count} scenarios")
    # protocol "tcp://" on 127.0.0.1 in both modes (in-process workers would otherwise talk
    # over Dask's "inproc://" transport, which takes no host); no dashboard.
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=args.processes, protocol="tcp://",
                      host="127.0.0.1", dashboard_address=None) as cluster, Client(cluster) as client:
        run = run_campaign(campaign, args.out, client=client, progress=False)
    rows = read_table(run.table) if run.table is not None else []
    for row in rows:
        print(f"joint {row['fault.joint']}, k = {row['fault.factor']}: peak |e| = {float(row['fault_peak_error']):.2e} "
              f"rad, recovered: {row['success']}")
    print(f"{run.done}/{run.total} done ({run.ran} run now) on {run.executor}; table: {run.table}")
    return {"run": run, "rows": rows}


if __name__ == "__main__":
    main(sys.argv[1:])
