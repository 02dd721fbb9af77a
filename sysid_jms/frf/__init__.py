"""FRF estimation: the stepped-sine estimator, FrequencyResponse records, and their files.

Fifth stage of the data flow; it reads archives. The estimator is model-free.
"""

from __future__ import annotations

from .archive import (
    MEASURED_OUTPUTS,
    describe_input,
    estimate_archive,
    frfs_from_estimates,
    load_frfs,
)
from .dwell import dwell_rule_for, relative_sigma, sigma_rule
from .estimator import (
    EstimatorSettings,
    StepEstimate,
    clear_plans,
    estimate_step,
    estimate_steps,
    prepare_plans,
)
from .io import FRF_FORMAT, FRF_SCHEMA_VERSION, read_frf, write_frf
from .response import CSV_COLUMNS, FLAGS, OUTPUT_UNITS, FrequencyResponse, MeasuredOutput
from .synthetic import synthetic_frf

__all__ = [
    "CSV_COLUMNS",
    "FLAGS",
    "FRF_FORMAT",
    "FRF_SCHEMA_VERSION",
    "MEASURED_OUTPUTS",
    "OUTPUT_UNITS",
    "EstimatorSettings",
    "FrequencyResponse",
    "MeasuredOutput",
    "StepEstimate",
    "clear_plans",
    "describe_input",
    "dwell_rule_for",
    "estimate_archive",
    "estimate_step",
    "estimate_steps",
    "frfs_from_estimates",
    "load_frfs",
    "prepare_plans",
    "read_frf",
    "relative_sigma",
    "sigma_rule",
    "synthetic_frf",
    "write_frf",
]
