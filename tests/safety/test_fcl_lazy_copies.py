"""Stage 3's fcl copies of the robot are built on first use (safety/mesh_tier._FclCopies), and
each is the object the eager build made: the same fcl answers at every pose."""

from __future__ import annotations

import fcl
import numpy as np
import pytest

from deepmp_edge.core.robot import HOME
from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety.clearance_rules import LADDER, _copies
from deepmp_edge.safety.mesh_tier import _EYE, _FclCopies, _bvh, _collide, _distance, _fcl_phantom, _fcl_robot, _place, _vertex_normals
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.sim.dome import contact_pose, dome_mesh

GEO = robot_geometry()
SAFETY = SafetyConfig.load()


def _eager(inflate_arm: float, inflate_tool: float) -> tuple[list, list]:
    """The eager build that _fcl_robot made before it was lazy (kept here as the reference)."""
    plain, inflated = [], []
    for g in range(len(GEO.names)):
        c = {"base": inflate_arm, "arm": inflate_arm, "tool": inflate_tool}.get(GEO.groups[g], 0.0)
        if GEO.boxes[g] is not None:
            half, local = GEO.boxes[g], GEO.box_poses[g]
            plain.append((fcl.CollisionObject(fcl.Box(*(2 * half))), local))
            inflated.append((fcl.CollisionObject(fcl.Box(*(2 * (half + c)))), local))
        else:
            v, f = GEO.vertices[g], GEO.faces[g]
            plain.append((fcl.CollisionObject(_bvh(v, f)), _EYE))
            inflated.append((fcl.CollisionObject(_bvh(v + c * _vertex_normals(v, f), f)), _EYE))
    return plain, inflated


@pytest.fixture(scope="module")
def near_poses():
    """Joint poses (K, 8, 4, 4) around the dome: contacts, near misses and far poses."""
    cases = [(0.002, 0.0), (0.004, 0.0), (-0.005, 0.03), (0.001, -0.02), (-0.02, 0.0), (-0.01, 0.02)]
    qs = np.array([HOME] + [contact_pose(press, dx) for press, dx in cases])  # 4 mm into the dome to 2 cm above
    return joint_poses(qs)


def test_nothing_is_built_before_it_is_asked_for():
    copies = _FclCopies(GEO, {"base": 0.01, "arm": 0.01, "tool": 0.005})
    assert len(copies) == len(GEO.names)
    assert all(b is None for b in copies._built)
    for g in range(len(GEO.names)):  # the local pose is known without building the object
        assert copies.local(g) is (_EYE if GEO.boxes[g] is None else GEO.box_poses[g])
    assert all(b is None for b in copies._built)
    first = copies[3]
    assert copies[3] is first and sum(b is not None for b in copies._built) == 1
    assert copies[3][1] is copies.local(3)


@pytest.mark.parametrize("extra", [0.0, *LADDER])
def test_lazy_copies_answer_as_the_eager_ones(near_poses, extra):
    arm, tool = SAFETY.clearance_phantom + extra, SAFETY.clearance_phantom_tool + extra
    lazy = _fcl_robot(arm, tool)
    eager = _eager(arm, tool)
    v, f = dome_mesh()
    phantom = _fcl_phantom(Scene(0.0, v, f))
    n_hit = n_near = 0
    for which in (0, 1):
        for g in range(len(GEO.names)):
            assert np.array_equal(lazy[which][g][1], eager[which][g][1])
            for pose in near_poses[:, GEO.joints[g]]:
                hit = _collide(_place(lazy[which][g], pose), phantom)
                assert hit == _collide(_place(eager[which][g], pose), phantom), (which, GEO.names[g])
                d = _distance(_place(lazy[which][g], pose), phantom)
                assert d == _distance(_place(eager[which][g], pose), phantom), (which, GEO.names[g])
                n_hit += hit
                n_near += 0 <= d < 0.02
    assert n_hit > 0 and n_near > 0  # the poses do exercise contacts and near misses


def test_clearance_copies_share_the_local_pose_without_building_them():
    plain, inflated, ladder = _copies(0.0123, 0.0045)  # keys no other test uses: a fresh cache entry
    built = [sum(b is not None for b in c._built) for c in [plain, inflated] + [cs for _, cs in ladder]]
    assert built == [0] * (2 + len(LADDER))
