"""The tasks of an examination, defined once: what each segment must do and where wedges run.

==========  ==================================================================================
task        what it is
==========  ==================================================================================
rtp         reach-to-palpate: from the robot's state (home) to contact at the nipple
wpp         a wedge palpation path: from contact at the nipple along the skin towards the
            phantom's edge, keeping contact
transfer    a geometric segment between two contacts (lift, hover, come down); no model
==========  ==================================================================================

The simulator (demonstrations), the planner (targets), the safety stage (contact rules) and the
task checks all read these values from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TaskSpec", "TASKS", "MODEL_TASKS", "WPP_ANGLES", "WPP_END_HEIGHT", "N_WEDGES", "task_spec"]

#: Wedge paths of an examination.
N_WEDGES = 7
#: Directions of the wedge paths in the phantom frame (rad from its +x axis): spread evenly
#: around the circle, path 1 along the phantom's +x axis.
WPP_ANGLES = np.arange(N_WEDGES) * (2 * np.pi / N_WEDGES)
WPP_ANGLES.setflags(write=False)
#: Wedge paths end where the skin is still this high above the phantom's support (metres):
#: further out the dome is steep (up to 50 degrees) and low, and a finger following its normal
#: brings the tactile patch and the hand within the safety stage's table clearance.
WPP_END_HEIGHT = 0.026


@dataclass(frozen=True)
class TaskSpec:
    """One task.

    Attributes
    ----------
    name : str
    learned : bool
        Planned by a zoo model (True) or geometric (transfer).
    contact : str
        Where the tactile finger may touch the phantom: 'end' (only in the final window of the
        phase), 'all' (along the whole path), 'ends' (only at both ends).
    """

    name: str
    learned: bool
    contact: str


TASKS: dict[str, TaskSpec] = {
    "rtp": TaskSpec("rtp", learned=True, contact="end"),
    "wpp": TaskSpec("wpp", learned=True, contact="all"),
    "transfer": TaskSpec("transfer", learned=False, contact="ends"),
}
#: Tasks a zoo model plans (model ids are ``<model>-<task>``).
MODEL_TASKS: tuple[str, ...] = tuple(k for k, v in TASKS.items() if v.learned)


def task_spec(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``name``; ``ValueError`` naming the known tasks otherwise."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"task: expected one of {', '.join(TASKS)}, got {name!r}") from None
