"""The paper's published accuracy (Sanni et al. 2022, Tables 1 and 2), defined once.

Copied from ``docs/facts.md`` section 4. AveMSE in rad^2, AveED in mm, per group: regions A-D for
reach-to-palpate (RTP-RGBD, Table 1), phantom configurations I-IV for the wedge palpation paths
(WPP, Table 2, by experiment). The benchmarks (:mod:`deepmp_edge.bench.accuracy`) and the zoo's
model card (:mod:`deepmp_edge.export.model_card`) print them beside our numbers.
"""

from __future__ import annotations

from typing import Sequence

__all__ = ["PAPER_SOURCE", "PAPER_NAMES", "RTP_GROUPS", "WPP_GROUPS", "PAPER_TABLE1", "PAPER_TABLE2", "paper_row"]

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


def paper_row(model: str, task: str, experiment: str = "WPP9") -> dict | None:
    """The paper's row of zoo model ``model`` (e.g. ``"cnn"``) for ``task``; None if it has none.

    WPP rows come from Table 2's ``experiment`` (the zoo's WPP models train on the WPP9 split).
    """
    table = PAPER_TABLE1 if task == "rtp" else PAPER_TABLE2.get(experiment, {})
    return table.get(model)
