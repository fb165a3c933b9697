"""Demonstration datasets: a simulated palpation scene that writes the paper's datasets
(RTP-RGBD, WPP, RTP-RGB) in their original on-disk layout, and readers for that layout.

Modules: :mod:`.phantom` (table and analytic phantom), :mod:`.render` (CPU RGB-D renderer),
:mod:`.demonstrations` (trajectory synthesis), :mod:`.layout` (reader), :mod:`.generate` (writer),
:mod:`.sheet` (contact sheet), :mod:`.dome` (the synthetic dome scene of the safety tests),
:mod:`.domain` (generator 2.0's domain randomisation and the held-out ``shift`` domain).
"""

from deepmp_edge.sim.generate import GENERATOR_VERSION, PAPER_SIZES, generate, sample_specs
from deepmp_edge.sim.layout import KINDS, Dataset, DatasetError, detect_kind, load_dataset

__all__ = [
    "GENERATOR_VERSION",
    "PAPER_SIZES",
    "KINDS",
    "Dataset",
    "DatasetError",
    "detect_kind",
    "generate",
    "load_dataset",
    "sample_specs",
]
