"""Batch conversion: many photos to many scene folders, on a local process pool or on Ray.

    from cast_sim.batch import BatchOptions, discover_inputs, run_batch
    result = run_batch(discover_inputs("frames/"), "scenes/", BatchOptions(jobs=2))

Each input becomes ``ROOT/NAME/`` (written by the worker; with Ray on a cluster ``ROOT`` must be
shared storage mounted at the same path on every node), with a completion marker so a second
run skips it; ``ROOT/summary.csv`` and ``ROOT/summary.json`` list every input's outcome.
"""

from cast_sim.batch.inputs import BatchItem, discover_inputs
from cast_sim.batch.options import BatchOptions
from cast_sim.batch.rows import BatchResult
from cast_sim.batch.run import MARKER, convert_one, run_batch, run_with_progress
from cast_sim.batch.summary import RichBatchProgress, render_summary, write_summary

__all__ = [
    "MARKER",
    "BatchItem",
    "BatchOptions",
    "BatchResult",
    "RichBatchProgress",
    "convert_one",
    "discover_inputs",
    "render_summary",
    "run_batch",
    "run_with_progress",
    "write_summary",
]
