"""The paper's published numbers and the Markdown / JSON writers of the benchmark results.

The constants are copied from ``docs/facts.md`` section 4 (Sanni et al. 2022,
Table 1: RTP-RGBD, Table 2: WPP). AveMSE in rad^2, AveED in mm.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Sequence

from deepmp_edge.io.files import jsonable, write_json, write_text

__all__ = [
    "PAPER_SOURCE",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PAPER_NAMES",
    "RTP_GROUPS",
    "WPP_GROUPS",
    "fmt",
    "markdown_table",
    "write_results",
]

PAPER_SOURCE = "Sanni et al. 2022, Tables 1 and 2, as transcribed in docs/facts.md section 4"
RTP_GROUPS = ("A", "B", "C", "D")
WPP_GROUPS = ("I", "II", "III", "IV")

#: Paper row name of each zoo model name.
PAPER_NAMES = {
    "cnn_residual": "CNN residual deep-MP",
    "cnn": "CNN deep-MP",
    "fc": "FC deep-MP",
    "pointnet": "PointNet deep-MP",
    "ddmp": "d-DMP",
}


def _row(mse: Sequence[float], ed: Sequence[float], groups: Sequence[str]) -> dict:
    return {"ave_mse": dict(zip(groups, mse)), "ave_ed_mm": dict(zip(groups, ed))}


#: Table 1 (RTP-RGBD), by zoo model name: {"ave_mse": {region: rad^2}, "ave_ed_mm": {region: mm}}.
PAPER_TABLE1 = {
    "cnn_residual": _row((0.0009, 0.0030, 0.0051, 0.0047), (24.6, 41.7, 72.1, 72.5), RTP_GROUPS),
    "cnn": _row((0.0016, 0.0031, 0.0037, 0.0041), (41.1, 48.0, 55.2, 58.5), RTP_GROUPS),
    "fc": _row((0.0047, 0.0051, 0.0058, 0.0082), (47.2, 63.3, 69.5, 83.8), RTP_GROUPS),
    "pointnet": _row((0.0095, 0.0169, 0.0233, 0.0191), (75.8, 192.3, 226.8, 167.7), RTP_GROUPS),
    "ddmp": _row((0.0117, 0.0109, 0.0172, 0.0226), (84.8, 66.5, 113.8, 132.6), RTP_GROUPS),
}

#: Table 2 (WPP), by experiment then zoo model name, per configuration I-IV.
PAPER_TABLE2 = {
    "WPP9": {
        "cnn": _row((0.0373, 0.0245, 0.0072, 0.0420), (67.4, 57.6, 53.9, 63.1), WPP_GROUPS),
        "cnn_residual": _row((0.0380, 0.0763, 0.0662, 0.0465), (61.3, 58.2, 89.3, 83.6), WPP_GROUPS),
        "ddmp": _row((1.0541, 1.4307, 1.7214, 1.7013), (487.0, 499.9, 399.8, 407.9), WPP_GROUPS),
    },
    "WPP4": {
        "cnn": _row((0.0340, 0.0617, 0.0441, 0.0756), (63.8, 112.9, 113.5, 61.4), WPP_GROUPS),
    },
}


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
    from deepmp_edge.io.zoo import ZooError, load_manifest

    try:
        return load_manifest(zoo_dir)["models"]
    except ZooError as exc:
        notes.append(f"no zoo: {exc}")
        return {}
