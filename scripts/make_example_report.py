"""Rebuild reports/example_report.html (and its FIT.json) from the example archives in data/.

Usage: python scripts/make_example_report.py
"""

from __future__ import annotations

from pathlib import Path

from sysid_jms.batch import fit_inputs
from sysid_jms.fit import FitSettings
from sysid_jms.report import write_report

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    archives = sorted((ROOT / "data").glob("*_example.h5"))
    if not archives:
        raise SystemExit("no example archives in data/: run scripts/make_examples.py first")
    out = ROOT / "reports"
    fit_json = out / "example_FIT.json"
    report = out / "example_report.html"
    for path in (fit_json, report):
        path.unlink(missing_ok=True)
    result = fit_inputs([a.relative_to(ROOT) for a in archives], FitSettings())
    result.write_json(fit_json)
    write_report([fit_json], report)
    print(f"{report.relative_to(ROOT)}: reduced chi2 {result.statistics.redchi:.3f}")


if __name__ == "__main__":
    main()
