"""What every bench prints: text for a person, or with ``--markdown`` a section of
docs/benchmarks.md (`bench/docs.py` runs the benches and writes that file).

A bench builds a `Section` — a title, lines of figures and tables — and calls `emit`;
the figures are the same either way, only their layout differs.  Its one JSON object
(for scripts) still goes to stdout after the text, never in markdown.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--markdown", action="store_true",
                    help="print a section of docs/benchmarks.md instead of text and JSON")


@dataclass
class Section:
    title: str
    what: str = ""  # one paragraph: what was measured, how
    parts: list[tuple[str, object]] = field(default_factory=list)

    def line(self, text: str) -> None:
        """One figure or finding, as a sentence."""
        self.parts.append(("line", text))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
        self.parts.append(("table", (list(header), [list(r) for r in rows])))

    def emit(self, args: argparse.Namespace, data: object | None = None) -> None:
        """Print the section (markdown with ``--markdown``, else text and then ``data``
        as one JSON line)."""
        print(self.markdown() if getattr(args, "markdown", False) else self.text())
        if data is not None and not getattr(args, "markdown", False):
            print(json.dumps(data, sort_keys=True))
        sys.stdout.flush()

    def text(self) -> str:
        out = [self.title]
        for kind, part in self.parts:
            if kind == "line":
                out.append(f"  {part}")
            else:
                header, rows = part  # type: ignore[misc]
                widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
                for r in (header, *rows):
                    cells = (str(c).ljust(w) for c, w in zip(r, widths, strict=True))
                    out.append("  " + "  ".join(cells))
        return "\n".join(out)

    def markdown(self) -> str:
        out = [f"## {self.title}", ""]
        if self.what:
            out += [self.what, ""]
        for kind, part in self.parts:
            if kind == "line":
                out.append(f"- {part}")
            else:
                header, rows = part  # type: ignore[misc]
                out += ["", "| " + " | ".join(map(str, header)) + " |",
                        "|" + "---|" * len(header)]
                out += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
                out.append("")
        return "\n".join(out).rstrip() + "\n"
