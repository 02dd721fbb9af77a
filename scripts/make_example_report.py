"""Rebuild reports/example_report.html (and its FIT.json) from the example archives in data/.

Also the pictures beside it: ``example_verdict.png`` (the top of the HTML
report, with its verdict box, as headless Chromium shows it) and
``example_report_page1.png`` (the first page of the PDF report).

Usage: python scripts/make_example_report.py
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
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
    verdict_png = out / "example_verdict.png"
    page_png = out / "example_report_page1.png"
    for path in (fit_json, report, verdict_png, page_png):
        path.unlink(missing_ok=True)
    result = fit_inputs([a.relative_to(ROOT) for a in archives], FitSettings())
    result.write_json(fit_json)
    write_report([fit_json], report)
    print(f"{report.relative_to(ROOT)}: reduced chi2 {result.statistics.redchi:.3f}")
    with tempfile.TemporaryDirectory() as tmp:
        pdf = Path(tmp) / "report.pdf"
        write_report([fit_json], pdf)
        import pypdfium2

        pypdfium2.PdfDocument(pdf)[0].render(scale=1.5).to_pil().save(page_png)
        print(f"{page_png.relative_to(ROOT)}: the PDF's first page")
        chromium = shutil.which("chromium")
        if chromium is None:
            print("no chromium: example_verdict.png not made")
            return
        subprocess.run(
            [
                chromium,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                f"--user-data-dir={tmp}/profile",
                "--window-size=1100,560",
                "--hide-scrollbars",
                f"--screenshot={verdict_png}",
                report.as_uri(),
            ],
            check=True,
            capture_output=True,
            timeout=120,
        )
        print(f"{verdict_png.relative_to(ROOT)}: the HTML report's verdict box")


if __name__ == "__main__":
    main()
