"""The short elbow sweep the batch tests record: 12 frequencies at 1 kHz, a few seconds each."""

from __future__ import annotations

from helpers import PROTOCOLS

SHORT = (
    (PROTOCOLS / "elbow_fe_decoupled.toml")
    .read_text()
    .replace("sample_rate_hz = 5000.0", "sample_rate_hz = 1000.0")
    .replace("count = 24", "count = 12")
    .replace("measure_cycles = 8", "measure_cycles = 4")
    .replace("measure_min_s = 1.0", "measure_min_s = 0.5")
)
