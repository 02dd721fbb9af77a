"""Regenerate the example archives in data/: dedicated and decoupled sweeps of the simulated elbow.

They are the shipped 1-80 Hz protocols made small (1 kHz sampling, 16
frequencies, shorter measurement windows), so the examples stay a few MB in
all, recorded with seeds 0 and 1 as ``sysid-jms run`` does. Their protocols are
written beside them. Usage: python scripts/make_examples.py
"""

from __future__ import annotations

from pathlib import Path

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import record_sweep
from sysid_jms.excitation import parse_protocol

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"


def small(text: str, name: str) -> str:
    return (
        text.replace("sample_rate_hz = 5000.0", "sample_rate_hz = 1000.0")
        .replace("count = 24", "count = 16")
        .replace("measure_cycles = 8", "measure_cycles = 6")
        .replace("measure_min_s = 1.0", "measure_min_s = 0.6")
        .replace(f'name = "{name}"', f'name = "{name}_example"')
    )


def main() -> None:
    for seed, name in enumerate(("elbow_fe_dedicated", "elbow_fe_decoupled")):
        text = small((ROOT / "protocols" / f"{name}.toml").read_text(), name)
        protocol = parse_protocol(text, source=f"{name}_example.toml")
        (DATA / f"{name}_example.toml").write_text(text)
        archive = DATA / f"{name}_example.h5"
        archive.unlink(missing_ok=True)
        record_sweep(protocol, archive, rig=SimulatedRig(seed=seed), seed=seed)
        print(f"{archive.relative_to(ROOT)}: {archive.stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
