"""A tiny block document rendered to both Markdown and standalone HTML (images embedded).

Used by :mod:`nldpc.report`; no dependency beyond the standard library.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Document"]

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 1100px;
       margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #ddd; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #eee; padding-bottom: .15em; margin-top: 1.8em; }
table { border-collapse: collapse; margin: .8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
pre { background: #f6f8fa; padding: .8em; overflow-x: auto; font-size: 0.88em; }
code { background: #f6f8fa; padding: 0 .2em; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.92em; color: #444; margin-top: .3em; }
"""


@dataclass
class Document:
    """Blocks in order: ``("h", level, text)``, ``("p", text)``, ``("list", items)``,
    ``("table", header, rows)``, ``("code", text, lang)``, ``("figure", name, path, caption, links)``."""

    title: str
    blocks: list[tuple] = field(default_factory=list)

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(("h", level, text))

    def para(self, text: str) -> None:
        self.blocks.append(("p", text))

    def items(self, items: list[str]) -> None:
        self.blocks.append(("list", list(items)))

    def table(self, header: list[str], rows: list[list]) -> None:
        self.blocks.append(("table", list(header), [list(r) for r in rows]))

    def code(self, text: str, lang: str = "") -> None:
        self.blocks.append(("code", text, lang))

    def figure(self, name: str, path: Path | None, caption: str, links: list[Path] | None = None) -> None:
        self.blocks.append(("figure", name, path, caption, list(links or [])))

    # ------------------------------------------------------------------ Markdown

    def to_markdown(self, base: Path) -> str:
        """Markdown with figures linked relative to ``base`` (the folder of the ``.md`` file)."""
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            kind = b[0]
            if kind == "h":
                out += [f"{'#' * b[1]} {b[2]}", ""]
            elif kind == "p":
                out += [b[1], ""]
            elif kind == "list":
                out += [f"- {it}" for it in b[1]] + [""]
            elif kind == "table":
                out += [_md_row(b[1]), _md_row(["---"] * len(b[1]))] + [_md_row(r) for r in b[2]] + [""]
            elif kind == "code":
                out += [f"```{b[2]}", b[1].rstrip("\n"), "```", ""]
            elif kind == "figure":
                _, name, path, caption, links = b
                if path is not None:
                    out += [f"![{name}]({_rel(path, base)})", ""]
                extra = " ".join(f"[{p.suffix[1:].upper()}]({_rel(p, base)})" for p in links)
                out += [f"*{caption}*" + (f" {extra}" if extra else ""), ""]
        return "\n".join(out).rstrip() + "\n"

    # ------------------------------------------------------------------ HTML

    def to_html(self) -> str:
        """A standalone HTML page: PNG figures embedded as data URIs, styles inline."""
        e = html.escape
        out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
               f"<title>{e(self.title)}</title><style>{_CSS}</style></head><body>", f"<h1>{e(self.title)}</h1>"]
        for b in self.blocks:
            kind = b[0]
            if kind == "h":
                out.append(f"<h{b[1]}>{_inline(b[2])}</h{b[1]}>")
            elif kind == "p":
                out.append(f"<p>{_inline(b[1])}</p>")
            elif kind == "list":
                out.append("<ul>" + "".join(f"<li>{_inline(it)}</li>" for it in b[1]) + "</ul>")
            elif kind == "table":
                head = "".join(f"<th>{_inline(str(c))}</th>" for c in b[1])
                body = "".join("<tr>" + "".join(f"<td>{_inline(str(c))}</td>" for c in r) + "</tr>" for r in b[2])
                out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
            elif kind == "code":
                out.append(f"<pre><code>{e(b[1])}</code></pre>")
            elif kind == "figure":
                _, name, path, caption, _links = b
                img = ""
                if path is not None and Path(path).is_file():
                    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
                    img = f'<img alt="{e(Path(path).name)}" src="data:image/png;base64,{data}">'
                out.append(f'<figure id="{e(name)}">{img}<figcaption>{_inline(caption)}</figcaption></figure>')
        out.append("</body></html>")
        return "\n".join(out) + "\n"


def _md_row(cells: list) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|").replace("\n", " ") for c in cells) + " |"


def _rel(path: Path, base: Path) -> str:
    try:
        return Path(path).resolve().relative_to(Path(base).resolve()).as_posix()
    except ValueError:
        return Path(path).as_posix()


def _inline(text: str) -> str:
    """Escape text and turn Markdown ``code`` spans and **bold** into HTML."""
    parts = html.escape(text).split("`")
    out = []
    for k, part in enumerate(parts):
        if k % 2:
            out.append(f"<code>{part}</code>")
        else:
            bold = part.split("**")
            out.append("".join(f"<b>{s}</b>" if j % 2 else s for j, s in enumerate(bold)))
    return "".join(out)
