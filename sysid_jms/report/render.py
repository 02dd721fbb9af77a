"""Writing the report: one self-contained HTML file, or a PDF with the same content."""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure

from .._files import write_text, write_with
from ..exceptions import FitError, InputFileError
from ..fit import FitResult
from .document import Block, build_document

__all__ = ["load_fits", "render_html", "write_pdf", "write_report"]

_CSS = """
body { font-family: system-ui, sans-serif; max-width: 72rem; margin: 2rem auto; padding: 0 1rem;
       color: #222; }
h1, h2 { border-bottom: 1px solid #ccc; padding-bottom: .2rem; }
table { border-collapse: collapse; margin: .5rem 0 1.5rem; font-size: .85rem; }
th, td { border: 1px solid #ccc; padding: .2rem .5rem; text-align: right; }
th { background: #f2f2f2; }
td:first-child, th:first-child { text-align: left; }
figure { margin: 1rem 0 2rem; }
figure img { max-width: 100%; height: auto; }
figcaption { font-size: .85rem; color: #555; }
pre { background: #f7f7f7; padding: .5rem; overflow-x: auto; font-size: .8rem; }
caption { text-align: left; font-weight: bold; padding: .3rem 0; }
"""


def load_fits(sources: Sequence[str | Path]) -> list[tuple[str, FitResult]]:
    """Read the fits to report: FIT.json files, or run folders that hold one.

    Each is read with :meth:`FitResult.read_json`: a regular file of at most
    64 MiB, strict JSON, every key the report uses checked.

    Raises
    ------
    InputFileError
        If a source is neither, or cannot be read.
    FitError
        If a FIT.json is not valid (the message names the file and key path).
    """
    fits = []
    for src in sources:
        path = Path(src)
        if path.is_dir():
            path = path / "FIT.json"
            if not os.path.lexists(path):
                raise InputFileError(f"{str(src)!r} holds no FIT.json")
        fits.append(
            (
                str(path.parent.name if path.name == "FIT.json" else path.stem),
                FitResult.read_json(path),
            )
        )
    return fits


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def render_html(blocks: Sequence[Block]) -> str:
    """Render blocks as one HTML page: inline CSS, figures as embedded PNG, no network."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>sysid_jms report</title>",
        f"<style>{_CSS}</style></head><body>",
    ]
    first = True
    for b in blocks:
        if b.kind == "heading":
            tag = "h1" if first else "h2"
            first = False
            parts.append(f"<{tag}>{html.escape(b.text)}</{tag}>")
        elif b.kind == "text":
            parts.append(f"<p>{html.escape(b.text)}</p>")
        elif b.kind == "code":
            parts.append(
                f"<details><summary>protocol</summary><pre>{html.escape(b.text)}</pre></details>"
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


def _text_page(pdf: PdfPages, lines: list[str], title: str = "") -> None:
    fig = Figure(figsize=(8.27, 11.69))
    y = 0.96
    if title:
        fig.text(0.06, y, title, fontsize=13, weight="bold", va="top", parse_math=False)
        y -= 0.04
    for line in lines:
        fig.text(0.06, y, line, fontsize=7.5, family="monospace", va="top", parse_math=False)
        y -= 0.016
    pdf.savefig(fig)


def write_pdf(blocks: Sequence[Block], path: str | Path) -> Path:
    """Write blocks as a PDF: text and tables as monospaced pages, figures as they are.

    The file is written atomically and never overwrites anything.

    Returns
    -------
    Path

    Raises
    ------
    InputFileError
        If something exists at ``path`` or it cannot be written.
    """
    return write_with(path, lambda fh: _pdf(blocks, fh), error=InputFileError)


def _pdf(blocks: Sequence[Block], fh: IO[bytes]) -> None:
    with PdfPages(fh) as pdf:
        lines: list[str] = []
        title = ""

        def flush() -> None:
            nonlocal lines, title
            while lines:
                _text_page(pdf, lines[:55], title)
                lines, title = lines[55:], ""

        for b in blocks:
            if b.kind == "heading":
                flush()
                title = f"{title}: {b.text}" if title else b.text  # headings with no text between
            elif b.kind in ("text", "code"):
                for para in b.text.splitlines() or [""]:
                    while len(para) > 110:
                        cut = para.rfind(" ", 0, 110)
                        cut = cut if cut > 0 else 110
                        lines.append(para[:cut])
                        para = para[cut:].lstrip()
                    lines.append(para)
                lines.append("")
            elif b.kind == "table":
                widths = [
                    max(len(h), *(len(r[i]) for r in b.rows)) if b.rows else len(h)
                    for i, h in enumerate(b.header)
                ]
                lines.append(b.text)
                lines.append("  ".join(h.ljust(w) for h, w in zip(b.header, widths, strict=True)))
                for row in b.rows:
                    lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)))
                lines.append("")
            elif b.kind == "figure" and b.figure is not None:
                flush()
                b.figure.suptitle(b.text, fontsize=8, parse_math=False)
                pdf.savefig(b.figure)
        flush()


def write_report(sources: Sequence[str | Path], out: str | Path, *, fmt: str | None = None) -> Path:
    """Build the report of the given fits and write it, atomically, as HTML or PDF.

    Parameters
    ----------
    sources : sequence of path
        FIT.json files, or run folders holding one.
    out : path
        The report to write (never overwritten).
    fmt : {"html", "pdf"}, optional
        Default: from the suffix of ``out``.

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
    fmt = fmt or ("pdf" if out.suffix.lower() == ".pdf" else "html")
    if fmt not in ("html", "pdf"):
        raise InputFileError(f"unknown report format {fmt!r}; use html or pdf")
    # fail before the slow part (publishing checks again, atomically, and never overwrites)
    if os.path.lexists(out):
        raise InputFileError(f"{str(out)!r} already exists; refusing to overwrite it")
    if not out.parent.is_dir():
        raise InputFileError(f"cannot write {str(out)!r}: no folder {str(out.parent)!r}")
    fits = load_fits(sources)
    # Numbers that are valid in a FIT.json but absurd (1e300 N/m) overflow the
    # model or the plots: one line, rather than warnings or a traceback.
    try:
        with np.errstate(divide="raise", over="raise", invalid="raise"):
            blocks = build_document(fits)
            if fmt == "pdf":
                return write_pdf(blocks, out)
            return write_text(out, render_html(blocks), error=InputFileError)
    except (FloatingPointError, OverflowError, np.linalg.LinAlgError) as exc:
        names = ", ".join(repr(str(s)) for s in sources[:3]) + (", ..." if len(sources) > 3 else "")
        raise FitError(
            f"cannot report {names}: its values are beyond what the model and the plots "
            f"can compute ({' '.join(str(exc).split())})"
        ) from None
