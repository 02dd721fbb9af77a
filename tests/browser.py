"""Lay an HTML page out in headless Chromium and measure it: the report's browser check.

Chromium is Debian's package (``.ci/run`` installs it when missing); without it
the tests that need it are skipped (``CHROMIUM is None``).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

_CHECK = r"""
window.addEventListener("load", function () {
  const out = {problems: [], figures: 0, boxes: 0};
  const vw = document.documentElement.clientWidth;
  if (document.documentElement.scrollWidth > vw + 1)
    out.problems.push("the page scrolls sideways: " + document.documentElement.scrollWidth);
  const shown = e => e.checkVisibility() && e.getBoundingClientRect().width > 0;
  for (const el of document.body.querySelectorAll("*")) {
    if (shown(el) && el.getBoundingClientRect().right > vw + 1)
      out.problems.push("wider than the window: " + el.tagName + " " + el.textContent.slice(0, 30));
  }
  const box = document.querySelector("section.verdict");
  out.boxes = document.querySelectorAll("section.verdict").length;
  if (!box || !shown(box) || box.getBoundingClientRect().top > 400 || box.offsetHeight < 40)
    out.problems.push("no verdict box at the top");
  for (const img of document.images) {
    out.figures += 1;
    const r = img.getBoundingClientRect();
    if (!(img.complete && img.naturalWidth > 0 && r.width > 100 && r.height > 100 && shown(img)))
      out.problems.push("figure not shown: " + img.alt.slice(0, 40));
  }
  const tags = "h1,h2,h3,p,caption,figcaption,th,td,summary,img,pre,section";
  const rects = Array.from(document.body.querySelectorAll(tags)).filter(shown)
    .map(e => [e, e.getBoundingClientRect()]);
  for (let i = 0; i < rects.length; i++) {
    for (let j = i + 1; j < rects.length; j++) {
      const [a, ra] = rects[i], [b, rb] = rects[j];
      if (a.contains(b) || b.contains(a)) continue;
      const ox = Math.min(ra.right, rb.right) - Math.max(ra.left, rb.left);
      const oy = Math.min(ra.bottom, rb.bottom) - Math.max(ra.top, rb.top);
      if (ox > 1 && oy > 1)
        out.problems.push("overlap: " + a.tagName + " '" + a.textContent.slice(0, 30) +
                          "' / " + b.tagName + " '" + b.textContent.slice(0, 30) + "'");
    }
  }
  const pre = document.createElement("pre");
  pre.id = "layout-check";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
"""


def layout(page: str, tmp_path: Path, width: int = 1100) -> dict:
    """Lay the page out in headless Chromium and return what the check script measured."""
    path = tmp_path / "page.html"
    path.write_text(page.replace("</body>", f"<script>{_CHECK}</script></body>"), "utf-8")
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--window-size={width},900",
            "--virtual-time-budget=10000",
            "--dump-dom",
            path.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    found = re.search(r'<pre id="layout-check">(.*?)</pre>', proc.stdout, re.S)
    assert found, proc.stderr[-2000:]
    return json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&"))
