"""Excitation: sweep protocols (parsing, validation) and the stepped-sine step sequence.

Second stage of the data flow; it uses only the model. Its names are imported
on first use.
"""

from __future__ import annotations

from .._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        ".protocol": (
            "DWELL_OUTPUTS",
            "HARMONICS",
            "MAX_ALPHA",
            "MAX_DWELL_S",
            "MIN_FREQUENCY_HZ",
            "NAME_PATTERN",
            "Amplitude",
            "FrequencyGrid",
            "Limits",
            "Protocol",
            "RigSpec",
            "Timing",
            "highest_frequency_hz",
            "load_protocol",
            "parse_protocol",
        ),
        ".sequence": (
            "Segment",
            "Step",
            "StepSequence",
            "build_sequence",
            "dwell_periods",
            "extend_step",
            "ramp_down_from",
            "sample_segments",
            "settle_floor_s",
        ),
    },
)
