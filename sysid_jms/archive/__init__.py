"""Archive: the HDF5 schema, crash-safe writing, reading, and resuming sweeps.

Fourth stage of the data flow; it uses the model, the excitation and the acquisition.
"""

from __future__ import annotations

from .importer import REQUIRED_COLUMNS, import_recording, read_recording
from .store import (
    FORMAT_NAME,
    SCHEMA_VERSION,
    ArchiveInfo,
    ArchiveWriter,
    StepInfo,
    iter_steps,
    read_info,
    read_step,
)
from .sweep import record_sweep

__all__ = [
    "FORMAT_NAME",
    "REQUIRED_COLUMNS",
    "SCHEMA_VERSION",
    "ArchiveInfo",
    "ArchiveWriter",
    "StepInfo",
    "import_recording",
    "iter_steps",
    "read_info",
    "read_recording",
    "read_step",
    "record_sweep",
]
