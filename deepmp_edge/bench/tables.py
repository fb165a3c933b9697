"""The Markdown / JSON writers of the benchmark results (the paper's numbers: :mod:`deepmp_edge.core.paper`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Sequence

from deepmp_edge.io.files import jsonable, write_json, write_text
from deepmp_edge.io.zoo import ZooError, load_manifest

__all__ = [
    "fmt",
    "markdown_table",
    "write_results",
]


def fmt(value: object, digits: int = 4) -> str:
    """A table cell: floats with ``digits`` significant figures, None / NaN as '-'."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        if value == 0:
            return "0"
        if abs(value) >= 100:
            return f"{value:.1f}"
        return f"{value:.{digits}g}"
    return str(value)


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A GitHub Markdown table; every row must have ``len(headers)`` cells.

    Raises
    ------
    ValueError
        A row of another length (a malformed table is a bug, not something to print).
    """
    head = [str(h) for h in headers]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for k, row in enumerate(rows):
        cells = [fmt(c).replace("|", "/") for c in row]
        if len(cells) != len(head):
            raise ValueError(f"rows[{k}]: expected {len(head)} cells, got {len(cells)}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_results(out_dir: str | Path, name: str, markdown: str, data: dict) -> tuple[Path, Path]:
    """Write ``name.md`` and ``name.json`` into ``out_dir`` (each atomically).

    Non-finite floats become JSON null; numpy values become plain numbers.

    Returns
    -------
    (markdown path, json path)
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = write_text(out / f"{name}.md", markdown.rstrip() + "\n")
    return md, write_json(out / f"{name}.json", jsonable(data, nonfinite_as_null=True))


def zoo_cards(zoo_dir: Path, notes: list[str]) -> dict:
    """The zoo's cards by model id, or none (with a note) when the zoo cannot be read.

    Benchmarks still run on a missing or broken zoo: the baselines need no model.
    """
    try:
        return load_manifest(zoo_dir)["models"]
    except ZooError as exc:
        notes.append(f"no zoo: {exc}")
        return {}
