"""Monte-Carlo campaigns: lockstep runs over seeds, each in a scenario its seed randomises.

``gcs campaign`` (``gcs/cli/campaign_cmd.py``) runs them on local processes or a Dask cluster:

- ``draws``: a seed's scenario draws (hot or cold, spawn jitter, the target's start and path,
  track noise), pure;
- ``runner``: one run (``run_seed``), executed wherever the executor puts it, and its row;
- ``store``: the campaign directory (``campaign.json``, ``runs.jsonl``), resuming;
- ``campaign``: ``run_campaign`` over any ``concurrent.futures.Executor``;
- ``executors``: the local process pool or a Dask cluster's executor;
- ``stats``: the campaign's numbers (rates, Clopper-Pearson intervals, decision times);
- ``report``: ``report.html`` and its plots from ``runs.jsonl``.

Imports ``gcs.lockstep`` (the one ``gcs`` module that imports ``sitl_sim``), ``gcs.config`` and
``gcs.core``; never ``sitl_sim`` itself (docs/architecture.md).
"""

from gcs.campaign.campaign import (
    CampaignOutcome,
    CampaignSpec,
    ProgressEvent,
    Tally,
    make_draws,
    run_campaign,
)
from gcs.campaign.draws import Draw, DrawParams, draw, is_hot
from gcs.campaign.store import CampaignError, read_rows

__all__ = ["CampaignError", "CampaignOutcome", "CampaignSpec", "Draw", "DrawParams", "ProgressEvent", "Tally",
           "draw", "is_hot", "make_draws", "read_rows", "run_campaign"]
