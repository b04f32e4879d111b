"""Fault campaigns: thousands of scenarios from one description, run locally or on Dask.

* :mod:`.spec`: :class:`Campaign` (base scenario + axes; grid or seeded random
  sampling), :func:`load_campaign` for TOML files;
* :mod:`.runner`: :func:`run_campaign`: batched chunks on local processes or a Dask
  cluster, resumable;
* :mod:`.store`: the durable results (``results.jsonl``) and the tables
  (``results.csv``, ``results.parquet``; pandas and pyarrow);
* :mod:`.summary`: printed table, plots, worst cases (scenario files written with tomli-w).

The format and guarantees are described in ``docs/campaigns.md``.  This package
depends on the core (scenarios, simulation); the core never imports it.
"""

from .runner import CampaignRun, run_campaign
from .spec import Campaign, PlannedScenario, load_campaign
from .store import (
    NONDETERMINISTIC_COLUMNS,
    CampaignChangedError,
    read_results,
    read_table,
    table_frame,
)

__all__ = [
    "NONDETERMINISTIC_COLUMNS",
    "Campaign",
    "CampaignChangedError",
    "CampaignRun",
    "PlannedScenario",
    "load_campaign",
    "read_results",
    "read_table",
    "run_campaign",
    "table_frame",
]
