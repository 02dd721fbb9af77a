"""Archive: the HDF5 schema, crash-safe writing, validated reading, and resuming sweeps.

Fourth stage of the data flow; it uses the model, the excitation and the
acquisition. Its names are imported on first use.
"""

from __future__ import annotations

from .._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        ".design": ("DesignRecord", "read_design"),
        ".importer": ("REQUIRED_COLUMNS", "import_recording", "read_recording"),
        ".reader": ("MAX_STEPS",),
        ".store": (
            "ABORT_KINDS",
            "DWELL_STOPS",
            "FORMAT_NAME",
            "MAX_ABS_SAMPLE",
            "MAX_SAMPLES",
            "MIN_COMMAND_MPS",
            "SCHEMA_VERSION",
            "ArchiveInfo",
            "ArchiveWriter",
            "StepInfo",
            "being_written",
            "iter_steps",
            "read_info",
            "read_protocol_text",
            "read_step",
        ),
        ".sweep": ("DwellRule", "record_sweep"),
    },
)
