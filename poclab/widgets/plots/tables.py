"""Plain-text tables of named rows of numbers, for notebooks and terminals (fixed width, deterministic)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from poclab.errors import PoclabError


def text_table(
    rows: Mapping[str, Mapping[str, float | None]], columns: Sequence[str] | None = None, digits: int = 4
) -> str:
    """An aligned table: one line per row name, one column per key (default: the first row's keys, in order).

    Values are printed with ``digits`` decimals; a missing key or None prints as ``-``, an infinite value as ``inf``.
    """
    if not rows:
        raise PoclabError("a table needs at least one row")
    columns = list(columns if columns is not None else next(iter(rows.values())).keys())
    lines = [["", *columns]]
    lines += [[name, *(_cell(values.get(c), digits) for c in columns)] for name, values in rows.items()]
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    text = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(line, widths)))
            for line in lines]
    text.insert(1, "-" * len(text[0]))
    return "\n".join(line.rstrip() for line in text)


def _cell(value: float | None, digits: int) -> str:
    if value is None:
        return "-"
    value = float(value)
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:.{digits}f}"
