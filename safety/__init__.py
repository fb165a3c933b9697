"""Motion-safety stage: nothing reaches the Panda unless it was made safe, then proved safe.

Public API::

    from safety import make_safe, SafePlan, SafetyReport, SafetyConfig, PlanRefused, Scene, \
        scene_from_depth, verify_plan, write_plan, read_plan

The six stages are described in :mod:`deepmp_edge.safety.pipeline`; every number they use lives in
:class:`SafetyConfig` (``safety/defaults.json``). Heavy dependencies (casadi, toppra, fcl, coal)
are imported only when a stage runs.
"""

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.pipeline import SafePlan, make_safe
from deepmp_edge.safety.plan_io import read_plan, write_plan
from deepmp_edge.safety.plan_schema import PlanFormatError, validate_plan_dict
from deepmp_edge.safety.report import (
    Check,
    CollisionRefusal,
    IndentationRefusal,
    JointLimitRefusal,
    PlanRefused,
    RetimingRefusal,
    SafetyReport,
    StartStateRefusal,
    VerificationRefusal,
)
from deepmp_edge.safety.scene import Scene, SceneConfig, SceneError, scene_from_depth
from deepmp_edge.safety.verify import verify_plan

__all__ = [
    "Check",
    "CollisionRefusal",
    "IndentationRefusal",
    "JointLimitRefusal",
    "PlanFormatError",
    "PlanRefused",
    "RetimingRefusal",
    "SafePlan",
    "SafetyConfig",
    "SafetyReport",
    "Scene",
    "SceneConfig",
    "SceneError",
    "StartStateRefusal",
    "VerificationRefusal",
    "make_safe",
    "read_plan",
    "scene_from_depth",
    "validate_plan_dict",
    "verify_plan",
    "write_plan",
]
