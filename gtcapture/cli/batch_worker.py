"""The batch's worker warm-up: every worker imports the stages' modules as it joins the cluster.

Registered by `gtcapture batch` on the cluster it runs on (a local one or one at --scheduler), so
each worker process pays its imports (open3d, scipy, rerun, numba's cached kernels: seconds)
once, before its first task, rather than inside the first task of every stage it happens to run
— the tasks' seconds, which the manifest records and the per-frame costs come from, are the
stages' own work.  Workers that join later are warmed up as they join.
"""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin


class WarmUp(WorkerPlugin):
    """Import every gtcapture command's modules on a worker."""

    name = "gtcapture-batch-warm-up"

    def setup(self, worker) -> None:
        from gtcapture.cli import build_parser

        build_parser()
