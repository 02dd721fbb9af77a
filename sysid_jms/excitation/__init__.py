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
            "HARMONICS",
            "MAX_ALPHA",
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
            "ramp_down_from",
            "sample_segments",
        ),
    },
)
