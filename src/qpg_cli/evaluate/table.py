"""Text tables of scores: number cells and aligned columns (the score table and the summary)."""

from __future__ import annotations

import math
from collections.abc import Sequence


def number(x: float | None, digits: int) -> str:
    """A score with ``digits`` decimals; ``–`` for none (or not finite)."""
    if x is None or not math.isfinite(x):
        return "–"
    # rounding noise of the Fréchet formula must not print as -0.000
    return f"{max(x, 0.0) if abs(x) < 10 ** -(digits + 1) else x:.{digits}f}"


def layout(rows: list[list[str]], aligns: Sequence[str]) -> list[str]:
    """Rows of cells as aligned text columns, the first row a header underlined with dashes."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(aligns))]
    lines = []
    for k, r in enumerate(rows):
        cells = [f"{v:{align}{w}}" for v, align, w in zip(r, aligns, widths, strict=True)]
        lines.append("  ".join(cells).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return lines
