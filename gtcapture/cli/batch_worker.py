"""The batch's worker warm-up: every worker imports the stages' modules as it joins the cluster.

Registered by `gtcapture batch` on the cluster it runs on (a local one or one at --scheduler), so
each worker process pays the imports of the stages' modules (open3d, scipy, rerun, numba's cached
kernels: seconds) once, before its first task, rather than inside the first task of every stage it
happens to run
— the tasks' seconds, which the manifest records and the per-frame costs come from, are the
stages' own work.  Workers that join later are warmed up as they join.
"""

from __future__ import annotations

import importlib

from distributed.diagnostics.plugin import WorkerPlugin


class WarmUp(WorkerPlugin):
    """Import the batch's tasks and every stage's command modules on a worker."""

    name = "gtcapture-batch-warm-up"

    def setup(self, worker) -> None:
        from gtcapture.cli import batch_tasks  # noqa: F401 — the import is the warm-up
        from gtcapture.cli.stage_keys import STAGES

        for stage in STAGES:
            for module in stage.code:
                importlib.import_module(module)
