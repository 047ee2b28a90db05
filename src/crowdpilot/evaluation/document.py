"""The report as a document: sections of blocks (text, code, tables, figures, clips), rendered to
self-contained HTML (figures and clips as base64 data URIs, inline CSS) and to Markdown (figures in
``figures/*.png`` beside it, clips by relative path). The same document gives the same bytes."""

from __future__ import annotations

import base64
import html
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Text:
    text: str  # `code` spans allowed


@dataclass(frozen=True)
class Code:
    text: str


@dataclass(frozen=True)
class Table:
    header: Sequence[str]
    rows: Sequence[Sequence[str]]
    caption: str = ""
    labels: int = 1  # leading label columns; the others hold numbers


@dataclass(frozen=True)
class Image:
    name: str  # figures/<name>.png
    title: str
    caption: str
    png: bytes


@dataclass(frozen=True)
class Clip:
    path: Path
    caption: str


@dataclass
class Section:
    title: str
    blocks: list = field(default_factory=list)


def _inline_html(text: str) -> str:
    parts = text.split("`")
    return "".join(f"<code>{html.escape(p)}</code>" if k % 2 else html.escape(p) for k, p in enumerate(parts))


CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1150px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; } h2 { border-bottom: 1px solid #bbb; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.6em 0 1.2em; font-size: 0.9em; }
th, td { border: 1px solid #999; padding: 0.2em 0.55em; text-align: right; }
th { background: #eee; } td.l { text-align: left; } caption { text-align: left; font-style: italic; padding: 0.2em 0; }
figure { margin: 1em 0; } figure img { max-width: 100%; } figcaption { font-style: italic; font-size: 0.9em; }
video { max-width: 100%; width: 480px; background: #000; }
pre { background: #f5f5f5; border: 1px solid #ccc; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
code { background: #f2f2f2; padding: 0 0.2em; }
"""


def render_html(title: str, intro: list, sections: list[Section]) -> str:
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           f"<title>{html.escape(title)}</title>", f"<style>{CSS}</style>", "</head>", "<body>",
           f"<h1>{html.escape(title)}</h1>"]
    out += [_html_block(b) for b in intro]
    for section in sections:
        out.append(f"<h2>{html.escape(section.title)}</h2>")
        out += [_html_block(b) for b in section.blocks]
    out += ["</body>", "</html>", ""]
    return "\n".join(out)


def _html_block(block: Any) -> str:
    if isinstance(block, Text):
        return f"<p>{_inline_html(block.text)}</p>"
    if isinstance(block, Code):
        return f"<pre>{html.escape(block.text)}</pre>"
    if isinstance(block, Table):
        rows = ["<table>"]
        if block.caption:
            rows.append(f"<caption>{_inline_html(block.caption)}</caption>")
        rows.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in block.header) + "</tr>")
        for row in block.rows:
            rows.append("<tr>" + "".join(f'<td class="l">{html.escape(c)}</td>' if k < block.labels
                                         else f"<td>{html.escape(c)}</td>" for k, c in enumerate(row)) + "</tr>")
        rows.append("</table>")
        return "\n".join(rows)
    if isinstance(block, Image):
        data = base64.b64encode(block.png).decode("ascii")
        return (f'<figure><img alt="{html.escape(block.title)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{_inline_html(block.caption)}</figcaption></figure>")
    if isinstance(block, Clip):
        data = base64.b64encode(block.path.read_bytes()).decode("ascii")
        return (f'<figure><video controls preload="metadata"><source src="data:video/mp4;base64,{data}" '
                f'type="video/mp4"></video><figcaption>{_inline_html(block.caption)}</figcaption></figure>')
    raise TypeError(f"no HTML for {block!r}")


def render_markdown(title: str, intro: list, sections: list[Section], out_dir: Path) -> str:
    out = [f"# {title}", ""]
    for b in intro:
        out += [_md_block(b, out_dir), ""]
    for section in sections:
        out += [f"## {section.title}", ""]
        for b in section.blocks:
            out += [_md_block(b, out_dir), ""]
    return "\n".join(out)


def _md_text(text: str) -> str:
    """``text`` with ``<`` and ``&`` outside `code` spans escaped, so it cannot turn into raw HTML."""
    parts = text.split("`")
    return "`".join(p if k % 2 else p.replace("&", "&amp;").replace("<", "&lt;") for k, p in enumerate(parts))


def _md_cell(text: str) -> str:
    return _md_text(text).replace("|", "\\|").replace("\n", " ")


def _md_block(block: Any, out_dir: Path) -> str:
    if isinstance(block, Text):
        return _md_text(block.text)
    if isinstance(block, Code):
        return f"```json\n{block.text}\n```"
    if isinstance(block, Table):
        lines = [f"*{_md_text(block.caption)}*", ""] if block.caption else []
        lines.append("| " + " | ".join(_md_cell(h) for h in block.header) + " |")
        lines.append("|" + "|".join(":---" if k < block.labels else "---:" for k in range(len(block.header))) + "|")
        lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
        return "\n".join(lines)
    if isinstance(block, Image):
        return f"![{block.title}](figures/{block.name}.png)\n\n*{_md_text(block.caption)}*"
    if isinstance(block, Clip):
        try:
            target = Path(os.path.relpath(block.path, out_dir)).as_posix()
        except ValueError:  # another drive
            target = block.path.as_posix()
        return f"[{_md_text(block.caption).replace('[', '(').replace(']', ')')}]({target.replace(' ', '%20')})"
    raise TypeError(f"no Markdown for {block!r}")
