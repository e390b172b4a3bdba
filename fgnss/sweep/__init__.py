"""Sweeps over drives and settings on Dask distributed (`fgnss sweep`): the manifest
(`manifest`), the runs on a LocalCluster or a cluster by address (`runner`), the results
table and its report page (`table`). Above the pipeline, beside the API."""

from fgnss.sweep.manifest import Manifest, RunSpec, expand, load_manifest
from fgnss.sweep.runner import run_sweep
from fgnss.sweep.table import SweepResult

__all__ = ["Manifest", "RunSpec", "SweepResult", "expand", "load_manifest", "run_sweep"]
