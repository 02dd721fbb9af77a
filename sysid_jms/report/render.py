"""Writing the report: one self-contained HTML file, or that HTML printed to PDF.

The PDF is the same HTML rendered by WeasyPrint with a print stylesheet: A4
pages, table headers repeated on every page a table spans, and long cells
wrapped rather than cut.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from matplotlib.figure import Figure

from .._files import write_text, write_with
from ..exceptions import FitError, InputFileError
from ..fit import FitResult
from ..fit.schedule_files import schedule_inputs
from .angles import angle_blocks
from .document import Block, build_document

__all__ = [
    "REPORT_SUFFIXES",
    "fit_paths",
    "load_fits",
    "render_html",
    "write_angles_report",
    "write_pdf",
    "write_report",
]

#: What a report file may be called: its format follows from its suffix.
REPORT_SUFFIXES = {".html": "html", ".pdf": "pdf"}

_CSS = """
body { font-family: "DejaVu Sans", system-ui, sans-serif; max-width: 72rem; margin: 2rem auto;
       padding: 0 1rem; color: #222; line-height: 1.35; }
h1, h2 { border-bottom: 1px solid #ccc; padding-bottom: .2rem; }
h1 { font-size: 1.6rem; }
h2 { font-size: 1.3rem; margin-top: 2rem; }
p { max-width: 60rem; overflow-wrap: break-word; }
table { border-collapse: collapse; margin: .5rem 0 1.5rem; font-size: .8rem; max-width: 100%; }
th, td { border: 1px solid #ccc; padding: .2rem .45rem; text-align: right;
         overflow-wrap: break-word; }
th { background: #f2f2f2; vertical-align: bottom; }
td:first-child, th:first-child { text-align: left; }
thead { display: table-header-group; }
tr { break-inside: avoid; }
figure { margin: 1rem 0 2rem; break-inside: avoid; }
figure img { max-width: 100%; height: auto; display: block; }
figcaption { font-size: .85rem; color: #555; max-width: 60rem; }
pre { background: #f7f7f7; padding: .5rem; font-size: .75rem; white-space: pre-wrap;
      overflow-wrap: anywhere; }
caption { text-align: left; font-weight: bold; padding: .3rem 0; caption-side: top; }
.verdict { border: 2px solid #888; border-radius: 6px; padding: .6rem 1rem; margin: 1rem 0;
           background: #f8f8f8; break-inside: avoid; max-width: 60rem; }
.verdict h3 { margin: 0 0 .4rem; font-size: 1.05rem; }
.verdict p { margin: .3rem 0; }
.verdict.ok { border-color: #2e7d32; background: #f1f8f1; }
.verdict.warnings { border-color: #c62828; background: #fdf2f2; }
.verdict.undetermined { border-color: #b26a00; background: #fdf7ec; }
@page { size: A4; margin: 14mm 12mm; }
@media print {
  body { max-width: none; margin: 0; padding: 0; font-size: 9.5pt; }
  table { font-size: 7.5pt; width: 100%; }
  th, td { padding: 1.5pt 3pt; }
  h2 { break-before: auto; break-after: avoid; }
  caption { break-after: avoid; }
  details > summary { font-weight: bold; }
}
"""


def fit_paths(sources: Sequence[str | Path]) -> list[Path]:
    """Give the FIT files of the sources: files, and run folders' FIT files.

    A run folder gives its FIT.json or, a run across angles, its
    ``FIT_<angle>deg.json`` files in the order of angle.

    Raises
    ------
    InputFileError
        If a folder holds neither.
    """
    out: list[Path] = []
    for src in sources:
        path = Path(src)
        if not path.is_dir():
            out.append(path)
            continue
        if os.path.lexists(path / "FIT.json"):
            out.append(path / "FIT.json")
            continue
        angles = sorted(path.glob("FIT_*deg.json"), key=_angle_of_name)
        if not angles:
            raise InputFileError(f"{str(src)!r} holds no FIT.json and no FIT_<angle>deg.json")
        out.extend(angles)
    return out


def _angle_of_name(path: Path) -> tuple[float, str]:
    """Sort key of a ``FIT_<angle>deg.json``: its angle, then its name."""
    try:
        angle = float(path.name[len("FIT_") : -len("deg.json")])
    except ValueError:
        angle = math.inf
    return (angle if math.isfinite(angle) else math.inf, path.name)


def load_fits(sources: Sequence[str | Path]) -> list[tuple[str, FitResult]]:
    """Read the fits to report: FIT files, or run folders that hold them (:func:`fit_paths`).

    Each is read with :meth:`FitResult.read_json`: a regular file of at most
    64 MiB, strict JSON, every key the report uses checked.

    Raises
    ------
    InputFileError
        If a source is neither, or cannot be read.
    FitError
        If a FIT.json is not valid (the message names the file and key path).
    """
    return _read_fits(fit_paths(sources))


def _read_fits(paths: Sequence[Path]) -> list[tuple[str, FitResult]]:
    """Read FIT files (:func:`load_fits`, the sources' files already found)."""
    fits = []
    for path in paths:
        if path.name == "FIT.json":
            title = path.absolute().parent.name or "FIT.json"
        else:
            title = path.stem
        fits.append((title, FitResult.read_json(path)))
    return fits


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def render_html(blocks: Sequence[Block], *, printable: bool = False) -> str:
    """Render blocks as one HTML page: inline CSS, figures as embedded PNG, no network.

    ``printable`` opens the collapsed blocks (protocol texts), for the PDF.
    """
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        "<title>sysid_jms report</title>",
        f"<style>{_CSS}</style></head><body>",
    ]
    for b in blocks:
        if b.kind == "heading":
            tag = f"h{min(max(b.level, 1), 4)}"
            parts.append(f"<{tag}>{html.escape(b.text)}</{tag}>")
        elif b.kind == "text":
            parts.append(f"<p>{html.escape(b.text)}</p>")
        elif b.kind == "box":
            tone = f" {b.tone}" if b.tone else ""
            body = "".join(f"<p>{html.escape(line)}</p>" for line in b.lines)
            parts.append(
                f'<section class="verdict{tone}"><h3>{html.escape(b.text)}</h3>{body}</section>'
            )
        elif b.kind == "code":
            state = " open" if printable else ""
            parts.append(
                f"<details{state}><summary>{html.escape(b.text)}</summary>"
                f"<pre>{html.escape(b.code)}</pre></details>"
            )
        elif b.kind == "table":
            head = "".join(f"<th>{html.escape(h)}</th>" for h in b.header)
            body = "".join(
                "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>"
                for row in b.rows
            )
            parts.append(
                f"<table><caption>{html.escape(b.text)}</caption><thead><tr>{head}</tr>"
                f"</thead><tbody>{body}</tbody></table>"
            )
        elif b.kind == "figure" and b.figure is not None:
            parts.append(
                f'<figure><img alt="{html.escape(b.text)}" '
                f'src="data:image/png;base64,{_png(b.figure)}">'
                f"<figcaption>{html.escape(b.text)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts)


def write_pdf(blocks: Sequence[Block], path: str | Path) -> Path:
    """Write blocks as a PDF: the report's HTML printed by WeasyPrint (A4, print stylesheet).

    The file is written atomically and never overwrites anything.

    Returns
    -------
    Path

    Raises
    ------
    InputFileError
        If something exists at ``path`` or it cannot be written.
    """
    page = render_html(blocks, printable=True)
    return write_with(path, lambda fh: _pdf(page, fh), error=InputFileError)


def _pdf(page: str, fh: IO[bytes]) -> None:
    import logging
    import warnings

    with warnings.catch_warnings():
        # WeasyPrint 70 warns when the system lacks HarfBuzz's subsetter, which it does
        # not yet need (fonts are then embedded whole): a note on the machine, not ours
        warnings.filterwarnings("ignore", "HarfBuzz-Subset", DeprecationWarning)
        import weasyprint

    logging.getLogger("weasyprint").setLevel(logging.ERROR)  # its font notes are not ours
    logging.getLogger("fontTools").setLevel(logging.ERROR)
    weasyprint.HTML(string=page, base_url=None).render().write_pdf(fh)


def write_report(
    sources: Sequence[str | Path], out: str | Path, *, fmt: str | None = None, db: bool = False
) -> Path:
    """Build the report of the given fits and write it, atomically, as HTML or PDF.

    Fits at the angles of a sweep across angles (each with its operating
    point) get the report across the range of motion first
    (:func:`write_angles_report`).

    Parameters
    ----------
    sources : sequence of path
        FIT files, or run folders holding them (:func:`fit_paths`).
    out : path
        The report to write (never overwritten).
    fmt : {"html", "pdf"}, optional
        Default: from the suffix of ``out`` (.html or .pdf; any other is refused).
    db : bool, optional
        Magnitudes in dB rather than on a log axis.

    Returns
    -------
    Path

    Raises
    ------
    InputFileError
        If a source cannot be read, or ``out`` exists or cannot be written.
    FitError
        If a FIT.json is not valid.
    """
    out = Path(out)
    if fmt is None:
        fmt = REPORT_SUFFIXES.get(out.suffix.lower())
        if fmt is None:
            raise InputFileError(
                f"cannot write a report to {str(out)!r}: its name must end in .html or .pdf"
            )
    if fmt not in ("html", "pdf"):
        raise InputFileError(f"unknown report format {fmt!r}; use html or pdf")
    # fail before the slow part (publishing checks again, atomically, and never overwrites)
    if os.path.lexists(out):
        raise InputFileError(f"{str(out)!r} already exists; refusing to overwrite it")
    if not out.parent.is_dir():
        raise InputFileError(f"cannot write {str(out)!r}: no folder {str(out.parent)!r}")
    paths = fit_paths(sources)
    fits = _read_fits(paths)
    if len(fits) > 1 and all(f.operating_point is not None for _, f in fits):
        # one per angle: the page across them (from the fits read here); with no fit
        # giving a point of the schedule, each fit's report, whose verdict says why (as run)
        try:
            build = _angles_build(paths, [f for _, f in fits], ())
        except FitError:
            pass
        else:
            return _write_blocks(build, out, fmt, [str(p) for p in paths])
    folders = [p.parent for p in paths]
    return _write_blocks(
        lambda: build_document(fits, db=db, folders=folders), out, fmt, [str(p) for p in paths]
    )


def _write_blocks(
    build: Callable[[], list[Block]], out: Path, fmt: str, names: Sequence[str]
) -> Path:
    """Build the blocks and write them; absurd numbers give one line, not a traceback."""
    # Numbers that are valid in a FIT.json but absurd (1e300 N/m) overflow the
    # model or the plots: one line, rather than warnings or a traceback.
    try:
        with np.errstate(divide="raise", over="raise", invalid="raise"):
            blocks = build()
            if fmt == "pdf":
                return write_pdf(blocks, out)
            return write_text(out, render_html(blocks), error=InputFileError)
    except (ArithmeticError, np.linalg.LinAlgError) as exc:
        shown = ", ".join(repr(n) for n in names[:3]) + (", ..." if len(names) > 3 else "")
        raise FitError(
            f"cannot report {shown}: its values are beyond what the model and the plots "
            f"can compute ({' '.join(str(exc).split())})"
        ) from None


def write_angles_report(
    sources: Sequence[str | Path],
    out: str | Path,
    *,
    check: Sequence[Any] = (),
    fmt: str | None = None,
    fits: Sequence[FitResult] | None = None,
) -> Path:
    """Write the report of a run across angles: the range-of-motion page, then each angle's fit.

    Parameters
    ----------
    sources : sequence of path
        One FIT file per angle.
    out : path
        The report (.html or .pdf; never overwritten).
    check : sequence of MotionCheckRow, optional
        The time-domain check of the schedule (simulated elbow only).
    fmt : {"html", "pdf"}, optional
        Default: from the suffix of ``out``.
    fits : sequence of FitResult, optional
        The sources, already read (else they are read here).

    Raises
    ------
    InputFileError, FitError
        As :func:`write_report`; FitError also when no fit gives a point of the schedule.
    """
    out = Path(out)
    fmt = fmt or REPORT_SUFFIXES.get(out.suffix.lower())
    if fmt not in ("html", "pdf"):
        raise InputFileError(
            f"cannot write a report to {str(out)!r}: its name must end in .html or .pdf"
        )
    if os.path.lexists(out):
        raise InputFileError(f"{str(out)!r} already exists; refusing to overwrite it")
    read = fits if fits is not None else [r for _, r in load_fits(sources)]
    build = _angles_build(sources, read, check)
    return _write_blocks(build, out, fmt, [str(s) for s in sources])


def _angles_build(
    sources: Sequence[str | Path], read: Sequence[FitResult], check: Sequence[Any]
) -> Callable[[], list[Block]]:
    """Give the builder of the report across angles; FitError if no fit gives a point."""
    inputs = schedule_inputs([(Path(src).name, r) for src, r in zip(sources, read, strict=True)])
    schedule = inputs.schedule()
    named = [(Path(src).stem, r) for src, r in zip(sources, read, strict=True)]
    folders = [Path(src).parent for src in sources]

    def build() -> list[Block]:
        blocks = [Block("heading", "sysid_jms identification report across angles", level=1)]
        blocks += angle_blocks(inputs.entries, schedule, check=check)
        blocks += [Block("text", f"Not in the schedule: {line}") for line in inputs.skipped]
        return blocks + build_document(named, folders=folders)[1:]

    return build
