"""deepmp-edge: deep movement primitives for robotic breast palpation, torch-free at the edge.

The public Python surface (stable; everything else is reached through its sub-package)::

    from deepmp_edge import Planner

    planner = Planner()                      # the zoo shipped inside the package
    plan = planner.plan(image, depth, "rtp")  # -> Plan (verified 1 kHz joint trajectory)

==================  ============================================================
name                what
==================  ============================================================
``Planner``         RGB-D frame -> zoo model -> ProMP -> safety stage -> Plan
``Plan``            one verified segment (joint trajectory, safety report)
``SafetyConfig``    every threshold of the motion-safety stage (frozen)
``PlanningConfig``  every number of the planner before the safety stage (frozen)
``ProMPConfig``     the ProMP basis (frozen)
``DeepMPError``     root of every error raised on purpose (exit 1)
``InputError``      a bad file, array or argument (exit 2)
``Refusal``         valid input, but no plan may be emitted (exit 3)
==================  ============================================================

The names are imported lazily (module ``__getattr__``), so ``import deepmp_edge`` and
``deepmp-edge --help`` load neither the planner's dependencies nor torch.
"""

from __future__ import annotations

import os
from importlib import import_module
from typing import TYPE_CHECKING

# The planner's linear algebra is small and dense (6x7 Jacobians, a 168x168 conditioning solve):
# a multithreaded BLAS only adds synchronisation to it. With OpenBLAS's default of one thread per
# core a warm exam took 1.8x the CPU on the 2-core machine (a 168x140 conditioning product 18x
# the wall time under load). One thread, unless the user sets it: this takes effect when numpy
# is imported after deepmp_edge (the CLI always is); a host process that imports numpy first
# (a ROS node) sets OPENBLAS_NUM_THREADS=1 in its environment itself (README).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    "Planner": "deepmp_edge.planning.planner",
    "Plan": "deepmp_edge.planning.planner",
    "SafetyConfig": "deepmp_edge.safety.config",
    "PlanningConfig": "deepmp_edge.planning.config",
    "ProMPConfig": "deepmp_edge.core.promp_config",
    "DeepMPError": "deepmp_edge.core.errors",
    "InputError": "deepmp_edge.core.errors",
    "Refusal": "deepmp_edge.core.errors",
}

__all__ = ["__version__", *_EXPORTS]

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from deepmp_edge.core.errors import DeepMPError, InputError, Refusal
    from deepmp_edge.core.promp_config import ProMPConfig
    from deepmp_edge.planning.config import PlanningConfig
    from deepmp_edge.planning.planner import Plan, Planner
    from deepmp_edge.safety.config import SafetyConfig


def __getattr__(name: str) -> object:
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'deepmp_edge' has no attribute {name!r}") from None
    value = getattr(import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
