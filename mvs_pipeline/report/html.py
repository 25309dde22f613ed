"""Small HTML building blocks for the run report: escaped text, tables, images and the page frame.

Everything is inline (CSS, one tiny script and the 3D viewer's script and data): the page opens
offline with no external fetches.
Images are files under ``OUT/report/`` referenced relatively, or data URIs when inlined.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..io.atomic import write_bytes_atomic

Html = str


def esc(value: Any) -> Html:
    return html.escape(str(value), quote=True)


def fmt(value: Any) -> str:
    """Human formatting of numbers (thousands separators, 3 significant decimals) and other values."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if value == int(value) and abs(value) >= 1000:
            return f"{int(value):,}"
        if abs(value) >= 100:
            return f"{value:,.1f}"
        return f"{value:.4g}"
    if value is None:
        return "-"
    if isinstance(value, (list, tuple, dict)) and len(value) == 0:
        return "none"
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, (int, float, str)) for v in value) and len(value) <= 12:
            return ", ".join(fmt(v) for v in value)
        return f"[{len(value)} items]"
    if isinstance(value, Mapping):
        return json.dumps(value, default=str)[:200]
    return str(value)


def tag(name: str, body: Html = "", cls: str | None = None, **attrs: Any) -> Html:
    attr = "".join(f' {k.rstrip("_").replace("_", "-")}="{esc(v)}"' for k, v in attrs.items() if v is not None)
    if cls:
        attr = f' class="{esc(cls)}"' + attr
    return f"<{name}{attr}>{body}</{name}>"


def table(header: Sequence[str] | None, rows: Iterable[Sequence[Html]], cls: str = "data") -> Html:
    """A table; cells are already-escaped HTML (use :func:`esc` / :func:`fmt` for values)."""
    head = "<tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>" if header else ""
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead>{head}</thead><tbody>{body}</tbody></table>'


def kv_table(items: Iterable[tuple[str, Any]]) -> Html:
    return table(None, ([esc(k), esc(fmt(v))] for k, v in items), cls="kv")


def note(text: str, kind: str = "missing") -> Html:
    """A highlighted line: ``missing`` (a stage or file absent), ``warn`` or ``info``."""
    return tag("p", esc(text), cls=f"note {kind}")


def badge(text: str, kind: str = "warn") -> Html:
    return tag("span", esc(text), cls=f"badge {kind}")


def details(summary: str, body: Html, open_: bool = False) -> Html:
    return f"<details{' open' if open_ else ''}><summary>{esc(summary)}</summary>{body}</details>"


def pre(text: str) -> Html:
    return tag("pre", esc(text))


def section(anchor: str, title: str, body: Html) -> Html:
    return f'<section id="{esc(anchor)}"><h2>{esc(title)}</h2>{body}</section>'


def figure(src: str, caption: Html = "", alt: str = "", cls: str = "") -> Html:
    cap = f"<figcaption>{caption}</figcaption>" if caption else ""
    return f'<figure class="{esc(cls)}"><img src="{esc(src)}" alt="{esc(alt)}" loading="eager">{cap}</figure>'


class Assets:
    """Writes the report's images and hands back the ``src`` to put in the page.

    Files go to ``folder`` (``OUT/report/``) and are referenced relative to the page; with
    ``inline`` they become data URIs and nothing is written. :meth:`prune` deletes images left
    from an earlier build that this build did not write.
    """

    def __init__(self, folder: Path, page_dir: Path, inline: bool = False) -> None:
        self.folder = Path(folder)
        self.page_dir = Path(page_dir)
        self.inline = inline
        self.written: set[str] = set()

    def add(self, filename: str, data: bytes) -> str:
        mime = "image/jpeg" if filename.lower().endswith((".jpg", ".jpeg")) else "image/png"
        if self.inline:
            return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")
        write_bytes_atomic(self.folder / filename, data)
        self.written.add(filename)
        return (self.folder / filename).relative_to(self.page_dir).as_posix()

    def prune(self) -> None:
        if not self.folder.is_dir():
            return
        for path in self.folder.iterdir():
            if path.suffix.lower() in (".png", ".jpg", ".jpeg") and path.name not in self.written:
                path.unlink()


_CSS = """
:root { --fg:#1d232b; --muted:#5d6773; --line:#d9dee4; --bg:#ffffff; --panel:#f5f7f9;
        --bad:#b3261e; --badbg:#fdecea; --warn:#8a5a00; --warnbg:#fff4d6; --ok:#1b6e3a; --okbg:#e5f4ea; }
* { box-sizing: border-box; }
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; color: var(--fg);
       background: var(--bg); margin: 0; font-size: 14px; line-height: 1.45; }
header { background: #23303d; color: #fff; padding: 14px 28px; }
header h1 { margin: 0; font-size: 21px; font-weight: 600; }
header .sub { color: #c6d0da; font-size: 13px; }
nav { position: sticky; top: 0; background: var(--panel); border-bottom: 1px solid var(--line);
      padding: 6px 28px; z-index: 2; }
nav a { margin-right: 16px; color: #21527a; text-decoration: none; font-weight: 500; }
main { padding: 6px 28px 40px; max-width: 1400px; }
section { border-bottom: 1px solid var(--line); padding-bottom: 12px; }
h2 { font-size: 18px; margin: 22px 0 8px; }
h3 { font-size: 15px; margin: 14px 0 6px; }
table { border-collapse: collapse; margin: 6px 0 10px; }
th, td { border: 1px solid var(--line); padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: var(--panel); font-weight: 600; }
table.kv td:first-child { color: var(--muted); }
.muted { color: var(--muted); }
.unused { color: #9aa3ad; }
.note { padding: 6px 10px; border-radius: 4px; margin: 6px 0; }
.note.missing { background: var(--badbg); color: var(--bad); }
.note.warn { background: var(--warnbg); color: var(--warn); }
.note.info { background: var(--panel); color: var(--muted); }
.badge { display: inline-block; padding: 0 6px; border-radius: 3px; font-size: 12px; font-weight: 600; }
.badge.warn { background: var(--warnbg); color: var(--warn); }
.badge.bad { background: var(--badbg); color: var(--bad); }
.badge.ok { background: var(--okbg); color: var(--ok); }
.badge.info { background: var(--panel); color: var(--muted); }
.row { display: flex; flex-wrap: wrap; gap: 10px; align-items: flex-start; }
figure { margin: 0; }
figure img { display: block; max-width: 100%; border: 1px solid var(--line); background: #fafafa; }
figcaption { font-size: 12px; color: var(--muted); margin-top: 2px; }
figure.thumb { width: 212px; }
figure.thumb img { width: 210px; }
figure.plot img { width: 520px; }
figure.render img { width: 380px; }
.depthrow { border-top: 1px solid var(--line); padding: 8px 0; }
.depthrow h3 { margin: 0 0 4px; font-size: 14px; }
.scalebar { width: 210px; height: 10px; border: 1px solid var(--line); margin-top: 3px; }
.scalelabels { width: 210px; display: flex; justify-content: space-between; font-size: 11px; color: var(--muted); }
.steps td, .steps th { padding: 1px 6px; font-size: 12px; }
pre { background: var(--panel); padding: 8px; overflow-x: auto; font-size: 12px; max-height: 420px; }
details { margin: 4px 0; }
summary { cursor: pointer; color: #21527a; }
.broken { color: var(--bad); font-size: 12px; padding: 20px 6px; border: 1px dashed var(--bad); width: 210px; }
.viewer canvas { display: block; width: 100%; height: 560px; border: 1px solid var(--line); background: #f5f7f9;
                 touch-action: none; cursor: grab; }
.viewer-bar { margin: 4px 0; display: flex; flex-wrap: wrap; gap: 12px; align-items: center; }
.viewer-bar input[type=range] { vertical-align: middle; width: 90px; }
@media print { .viewer { display: none; } }
"""

# Counts images that loaded and replaces broken ones with a visible message (e.g. when report.html
# was copied without its report/ folder); the counts land on <body> for headless checks.
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0, bad = 0;
  for (var i = imgs.length - 1; i >= 0; i--) {
    var im = imgs[i];
    if (im.complete && im.naturalWidth > 0) { ok++; continue; }
    bad++;
    var d = document.createElement('div');
    d.className = 'broken';
    d.textContent = 'image not found: ' + im.getAttribute('src').slice(0, 80) +
      ' (keep the report/ folder next to report.html)';
    im.parentNode.replaceChild(d, im);
  }
  document.body.setAttribute('data-images-loaded', ok);
  document.body.setAttribute('data-images-broken', bad);
});
"""


def page(title: str, subtitle: Html, nav: Sequence[tuple[str, str]], body: Html) -> Html:
    links = "".join(f'<a href="#{esc(a)}">{esc(t)}</a>' for a, t in nav)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{esc(title)}</title>"
        f"<style>{_CSS}</style><script>{_SCRIPT}</script></head>"
        f"<body><header><h1>{esc(title)}</h1><div class=\"sub\">{subtitle}</div></header>"
        f"<nav>{links}</nav><main>{body}</main></body></html>\n"
    )
