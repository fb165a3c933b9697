"""Benchmarks of deepmp-edge: the paper's accuracy tables beside ours, baselines, CPU latency.

Modules: :mod:`.accuracy` (Table 1 / Table 2 on the held-out test splits, with the safety stage),
:mod:`.baselines` (mean ProMP, nearest neighbour in bottleneck space, classical detection + IK),
:mod:`.latency` (onnxruntime vs torch eager, int8, safety stage, warm and cold planning, FLOP
floor; its parts: :mod:`.latency_options`, :mod:`.timing`, :mod:`.flops`, :mod:`.quantize`,
:mod:`.plan_latency`, :mod:`.safety_internals`, :mod:`.latency_markdown`), :mod:`.tables` (Markdown and JSON writers; the paper's numbers are :mod:`deepmp_edge.core.paper`), :mod:`.machine` (what
the numbers were measured on). Torch-free: the torch timing lives in ``export/bench_torch.py``
and is imported only when asked for.
"""

from deepmp_edge.bench.tables import write_results
from deepmp_edge.core.paper import PAPER_SOURCE

__all__ = ["PAPER_SOURCE", "write_results"]
