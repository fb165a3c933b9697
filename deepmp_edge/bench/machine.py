"""What the benchmark numbers were measured on: CPU, cores, memory, library versions, matmul peak."""

from __future__ import annotations

import os
import platform
import sys
import time
from importlib import metadata

import numpy as np

__all__ = ["PACKAGES", "cpu_model", "describe", "matmul_gflops"]

#: Distributions whose versions are recorded (read from their metadata: nothing is imported).
PACKAGES = ("numpy", "onnxruntime", "onnx", "torch", "opencv-python-headless", "pin", "casadi", "toppra", "python-fcl", "deepmp-edge")


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (or platform.processor() elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _memory_gib() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def matmul_gflops(n: int = 2048, repeats: int = 5) -> float:
    """Best measured float32 numpy matmul rate, GFLOP/s, with numpy's own BLAS threads.

    The best of ``repeats`` runs of an (n, n) @ (n, n) product (2 n^3 flops): the practical
    dense peak of this machine, used as the floor's assumed peak.
    """
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    a @ b  # warm-up (BLAS thread pool start)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best / 1e9


def describe(measure_peak: bool = True) -> dict:
    """Machine description recorded with every result file.

    Returns
    -------
    dict with ``cpu``, ``logical_cores``, ``usable_cores`` (the affinity mask), ``memory_gib``,
    ``python``, ``platform``, ``packages`` {name: version or None}, and ``matmul_gflops``
    (numpy float32 matmul with all usable cores) when ``measure_peak``.
    """
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    info = {
        "cpu": cpu_model(),
        "logical_cores": os.cpu_count(),
        "usable_cores": usable,
        "memory_gib": _memory_gib(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": versions,
    }
    if measure_peak:
        info["matmul_gflops"] = round(matmul_gflops(), 2)
    return info
