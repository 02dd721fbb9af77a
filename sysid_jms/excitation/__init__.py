"""Excitation: sweep protocols (parsing, validation) and the stepped-sine step sequence.

Second stage of the data flow; it uses only the model.
"""

from __future__ import annotations

from .protocol import (
    HARMONICS,
    MAX_ALPHA,
    MIN_FREQUENCY_HZ,
    NAME_PATTERN,
    Amplitude,
    FrequencyGrid,
    Limits,
    Protocol,
    RigSpec,
    Timing,
    highest_frequency_hz,
    load_protocol,
    parse_protocol,
)
from .sequence import (
    Segment,
    Step,
    StepSequence,
    build_sequence,
    ramp_down_from,
    sample_segments,
)

__all__ = [
    "HARMONICS",
    "MAX_ALPHA",
    "MIN_FREQUENCY_HZ",
    "NAME_PATTERN",
    "Amplitude",
    "FrequencyGrid",
    "Limits",
    "Protocol",
    "RigSpec",
    "Segment",
    "Step",
    "StepSequence",
    "Timing",
    "build_sequence",
    "highest_frequency_hz",
    "load_protocol",
    "parse_protocol",
    "ramp_down_from",
    "sample_segments",
]
