"""A small, self-contained HTML page: inline CSS, no script, no network; figures are PNG files
beside it, referenced by file name, so the folder opens offline in any browser and can be copied
or mailed whole."""

from __future__ import annotations

import html
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 2em auto;
       max-width: 1100px; color: #222; line-height: 1.4; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 1.8em; }
.sub { color: #555; margin-top: 0; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.95em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 0.8em 0; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #444; font-size: 0.92em; }
.warn { color: #a33; font-weight: 600; }
.ok { color: #2a7a2a; font-weight: 600; }
.note { color: #555; font-size: 0.92em; }
"""


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt(x: Any, spec: str = ".2f", unit: str = "") -> str:
    """A number for a table: '–' for a missing or non-finite value."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return f"{format(x, spec)}{(' ' + unit) if unit else ''}"
    return str(x)


def fmt_joints(values: Sequence[Any] | None, spec: str = ".2f") -> str:
    if not values:
        return "–"
    return ", ".join(fmt(v, spec) for v in values)


@dataclass
class Page:
    title: str
    subtitle: str = ""
    parts: list[str] = field(default_factory=list)

    def heading(self, text: str, anchor: str | None = None) -> None:
        a = f' id="{esc(anchor)}"' if anchor else ""
        self.parts.append(f"<h2{a}>{esc(text)}</h2>")

    def para(self, text: str, cls: str | None = None) -> None:
        c = f' class="{cls}"' if cls else ""
        self.parts.append(f"<p{c}>{esc(text)}</p>")

    def table(
        self, header: Sequence[str], rows: Iterable[Sequence[Any]], table_id: str | None = None
    ) -> None:
        """Cells are escaped; a cell that is a number is right-aligned."""
        tid = f' id="{esc(table_id)}"' if table_id else ""
        out = [
            f"<table{tid}><thead><tr>"
            + "".join(f"<th>{esc(h)}</th>" for h in header)
            + "</tr></thead><tbody>"
        ]
        for row in rows:
            cells = []
            for c in row:
                num = isinstance(c, (int, float)) and not isinstance(c, bool)
                text = str(c) if isinstance(c, int) else fmt(c)
                cells.append(f'<td class="num">{esc(text)}</td>' if num else f"<td>{esc(c)}</td>")
            out.append("<tr>" + "".join(cells) + "</tr>")
        out.append("</tbody></table>")
        self.parts.append("".join(out))

    def figure(self, file: str, caption: str, alt: str) -> None:
        self.parts.append(
            f'<figure><img src="{esc(file)}" alt="{esc(alt)}" class="fig">'
            f"<figcaption>{esc(caption)}</figcaption></figure>"
        )

    def render(self) -> str:
        sub = f'<p class="sub">{esc(self.subtitle)}</p>' if self.subtitle else ""
        return (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{esc(self.title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{esc(self.title)}</h1>{sub}" + "\n".join(self.parts) + "</body></html>\n"
        )
