"""Markdown output of the report's tables (GitHub-flavoured pipe tables)."""

from __future__ import annotations

from collections.abc import Sequence

from bench.report.tables import Table


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|")


def to_markdown(table: Table) -> str:
    """GitHub-flavoured Markdown: bold title, pipe table, caption and footnotes."""
    lines = [f"**{table.title}**", ""]
    lines.append("| " + " | ".join(_md_escape(h) for h in table.header) + " |")
    lines.append("|" + "|".join(":---" if a == "l" else "---:" for a in table.align) + "|")
    for row in table.rows:
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    if table.caption or table.notes:
        lines.append("")
        lines += [f"{c}  " for c in table.caption] + [f"{n}  " for n in table.notes]
        lines[-1] = lines[-1].rstrip()
    return "\n".join(lines) + "\n"


def tables_markdown(tables: Sequence[Table]) -> str:
    return "\n".join(to_markdown(t) for t in tables)
