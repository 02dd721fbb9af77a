"""Regenerate data/sample_recording.csv: a recording as another lab's software would save it.

It is the smoke protocol's decoupled sweep (alpha = 1.5) made small: four
frequencies (2, 5, 10 and 20 Hz) at 400 Hz sampling, played on the simulated
elbow JMS with seed 3 and written as the CSV that ``sysid-jms import`` reads
(``time_s, command_mps, tension_n, position_m, frequency_hz``; docs/frf.md),
under 200 kB. Usage: python scripts/make_sample_recording.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from sysid_jms._files import write_with
from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import iter_steps, record_sweep
from sysid_jms.excitation import parse_protocol

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "data" / "sample_recording.csv"
COLUMNS = ("time_s", "command_mps", "tension_n", "position_m")


def protocol_text() -> str:
    return (
        (ROOT / "protocols" / "smoke.toml")
        .read_text()
        .replace('name = "smoke"', 'name = "sample_recording"')
        .replace("sample_rate_hz = 5000.0", "sample_rate_hz = 400.0")
        .replace("values_hz = [2.0, 5.0, 10.0, 20.0, 50.0]", "values_hz = [2.0, 5.0, 10.0, 20.0]")
    )


def main() -> None:
    protocol = parse_protocol(protocol_text(), source="sample_recording.toml")
    with tempfile.TemporaryDirectory() as tmp:
        archive = Path(tmp) / "sample.h5"
        record_sweep(protocol, archive, rig=SimulatedRig(seed=3), seed=3)
        rows = [
            np.column_stack([*(d[c] for c in COLUMNS), np.full(d["time_s"].size, s.frequency_hz)])
            for s, d in iter_steps(archive)
        ]
    table = np.concatenate(rows)

    def write(fh) -> None:
        fh.write(",".join((*COLUMNS, "frequency_hz")) + "\n")
        for row in table:
            fh.write(",".join(f"{v:.6g}" for v in row) + "\n")

    write_with(OUT, write, text=True, replace=True)
    print(f"{OUT.relative_to(ROOT)}: {len(table)} rows, {OUT.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
