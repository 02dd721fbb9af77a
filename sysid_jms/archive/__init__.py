"""Archive: the HDF5 schema, crash-safe writing, validated reading, and resuming sweeps.

Fourth stage of the data flow; it uses the model, the excitation and the acquisition.
"""

from __future__ import annotations

from .importer import REQUIRED_COLUMNS, import_recording, read_recording
from .reader import MAX_STEPS
from .store import (
    ABORT_KINDS,
    FORMAT_NAME,
    MAX_ABS_SAMPLE,
    MAX_SAMPLES,
    MIN_COMMAND_MPS,
    SCHEMA_VERSION,
    ArchiveInfo,
    ArchiveWriter,
    StepInfo,
    being_written,
    iter_steps,
    read_info,
    read_protocol_text,
    read_step,
)
from .sweep import record_sweep

__all__ = [
    "ABORT_KINDS",
    "FORMAT_NAME",
    "MAX_ABS_SAMPLE",
    "MAX_SAMPLES",
    "MAX_STEPS",
    "MIN_COMMAND_MPS",
    "REQUIRED_COLUMNS",
    "SCHEMA_VERSION",
    "ArchiveInfo",
    "ArchiveWriter",
    "StepInfo",
    "being_written",
    "import_recording",
    "iter_steps",
    "read_info",
    "read_protocol_text",
    "read_recording",
    "read_step",
    "record_sweep",
]
