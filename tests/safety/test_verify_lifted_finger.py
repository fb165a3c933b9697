"""Stage 6's indentation rule through its first lifted-finger pair (the survivor M left open:
``verify._run_verify`` classifying a hit of ``panda_leftfinger_0_lifted`` as an early touch, which a
wedge may make, instead of an indentation, which it may not).

A static wedge plan at a contact pose on the dome, against a 4 mm cube of "phantom" placed inside
the copy of ``panda_leftfinger_0`` moved back along the finger's axis by the indentation limit and
clear of every other lifted part: the finger's body reaches more than the limit into that skin.
Its twin, the same cube 3 cm aside (clear of the finger), passes the rule. Both plans fail ``verify.contact.lift`` (the contact point is far above the cube's
table), so the test reads the report's checks rather than the first reason.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.robot import forward_kinematics
from deepmp_edge.safety import SafetyConfig
from deepmp_edge.safety.report import VerificationRefusal
from deepmp_edge.safety.robot_geometry import box_mesh, joint_poses, robot_geometry
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.verify import verify_plan
from deepmp_edge.sim.dome import contact_pose


def _checks(scene: Scene, q: np.ndarray, config: SafetyConfig) -> dict:
    t = np.arange(0.0, 0.2, 0.001)
    try:
        rep = verify_plan((t, np.repeat(q[None], len(t), axis=0)), scene, "wpp", config, q)
    except VerificationRefusal as exc:
        rep = exc.report
    return {c.name: c for c in rep.checks}


@pytest.fixture(scope="module")
def setting():
    config = SafetyConfig.load()
    q = contact_pose(0.002)
    geo = robot_geometry()
    g = geo.names.index("panda_leftfinger_0")
    m = joint_poses(q[None])[0][geo.joints[g]]
    approach = forward_kinematics(q)[1][:, 2]  # into the skin
    lifted = geo.vertices[g] @ m[:3, :3].T + m[:3, 3] - config.indentation_limit * approach
    return config, q, lifted.mean(axis=0), approach


def _cube(centre: np.ndarray) -> Scene:
    v, f = box_mesh(np.full(3, 0.002))
    return Scene(0.0, v + centre, f)


def test_the_first_lifted_finger_part_too_deep_is_an_indentation(setting):
    config, q, centre, _ = setting
    checks = _checks(_cube(centre), q, config)
    c = checks["verify.collision.indentation"]
    assert not c.passed and "panda_leftfinger_0_lifted" in c.detail, c


def test_its_twin_clear_of_the_finger_passes_the_rule(setting):
    config, q, centre, _ = setting
    checks = _checks(_cube(centre + np.array([0.03, 0.0, 0.0])), q, config)
    assert checks["verify.collision.indentation"].passed
