"""One way to write a Markdown table, for the report, the lab and the evaluation suite."""

from __future__ import annotations

from collections.abc import Sequence

Cell = str | int | float | bool | None


def format_cell(value: Cell, digits: int = 3) -> str:
    """Floats to ``digits`` decimals, booleans as on/off, None as an empty cell."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(
    header: Sequence[str],
    rows: Sequence[Sequence[Cell]],
    *,
    digits: int = 3,
    right_aligned: Sequence[int] = (),
) -> str:
    """A GitHub-flavoured Markdown table; the columns ``right_aligned`` (indices) align right."""
    align = ["---:" if k in right_aligned else "---" for k in range(len(header))]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    for row in rows:
        if len(row) != len(header):
            raise ValueError(f"a row has {len(row)} cells for {len(header)} columns: {list(row)}")
        lines.append("| " + " | ".join(format_cell(v, digits) for v in row) + " |")
    return "\n".join(lines)
