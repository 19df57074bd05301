"""Outputs that are never half-written, and the run directory (stage cache, manifest, environment)."""

from dkl2prism.io.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from dkl2prism.io.rundir import RUN_FORMAT_VERSION, RunDir, load_summary, stage_key

__all__ = [
    "RUN_FORMAT_VERSION",
    "RunDir",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "load_summary",
    "stage_key",
]
