"""LaTeX output: booktabs tables in one standalone-compilable document.

``tables.tex`` is a complete ``article`` (``booktabs``, ``geometry``); each table is also
written alone as a ``tabular`` fragment (``tex/<name>.tex``) to ``\\input`` in a paper.
Cell text is escaped (``\\ & % $ # _ { } ~ ^``) and the few non-ASCII symbols the report
uses are mapped to math-mode commands, so the output compiles with plain ``pdflatex``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from bench.report.tables import Table

_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
            "_": r"\_", "{": r"\{", "}": r"\}", "~": r"$\sim$",
            "^": r"\textasciicircum{}", "±": r"$\pm$", "≈": r"$\approx$", "≥": r"$\geq$",
            "≤": r"$\leq$", "→": r"$\rightarrow$", "<": r"$<$", ">": r"$>$", "–": "--",
            "—": "---", "·": r"$\cdot$", "×": r"$\times$"}
_ESC_RE = re.compile("|".join(re.escape(k) for k in _ESCAPES))

PREAMBLE = r"""\documentclass{article}
\usepackage[T1]{fontenc}
\usepackage[utf8]{inputenc}
\usepackage[a4paper,landscape,margin=1.5cm]{geometry}
\usepackage{booktabs}
\begin{document}
"""


def escape(text: str) -> str:
    """Text made safe for LaTeX (special characters escaped, non-ASCII mapped)."""
    out = _ESC_RE.sub(lambda m: _ESCAPES[m.group(0)], text)
    # Anything else outside ASCII would need a font package: replace it visibly.
    return "".join(c if ord(c) < 128 else "?" for c in out)


def to_tabular(table: Table) -> str:
    """The table as a booktabs ``tabular`` (no float, no caption)."""
    lines = [rf"\begin{{tabular}}{{{table.align}}}", r"\toprule",
             " & ".join(escape(h) for h in table.header) + r" \\", r"\midrule"]
    lines += [" & ".join(escape(c) for c in row) + r" \\" for row in table.rows]
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def to_table_env(table: Table) -> str:
    """A ``table`` float: title as caption, tabular, then caption lines and footnotes."""
    notes = " ".join(escape(t) for t in table.caption + table.notes)
    body = [r"\begin{table}[htbp]", r"\centering", r"\footnotesize",
            rf"\caption{{{escape(table.title)}}}", rf"\label{{tab:{_label(table.name)}}}",
            to_tabular(table).rstrip("\n")]
    if notes:
        body += [r"\par\smallskip", rf"\parbox{{0.95\linewidth}}{{\scriptsize {notes}}}"]
    body.append(r"\end{table}")
    return "\n".join(body) + "\n"


def _label(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9:-]+", "-", name)


def document(tables: Sequence[Table], *, title: str = "") -> str:
    """A complete standalone document holding every table."""
    parts = [PREAMBLE]
    if title:
        parts.append(rf"\section*{{{escape(title)}}}" + "\n")
    for i, t in enumerate(tables):
        parts.append(to_table_env(t) + "\n")
        if i % 3 == 2:  # flush floats: LaTeX holds at most 18 unplaced ones
            parts.append(r"\clearpage" + "\n")
    parts.append(r"\end{document}" + "\n")
    return "".join(parts)
