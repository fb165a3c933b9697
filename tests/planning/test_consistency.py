"""Image/depth consistency and texture-free images (issue 13, S2/S3), on rendered frames."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.planning.config import ConsistencyConfig
from deepmp_edge.planning.consistency import (
    InconsistentFrame,
    check_frame_consistency,
    consistency,
    texture_stats,
)


@pytest.fixture(scope="module")
def frames():
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    rng = np.random.default_rng(0)
    out = []
    for _ in range(8):
        ph = Phantom(0.425 + rng.uniform(-0.05, 0.05), -0.03 + rng.uniform(-0.05, 0.05), rng.uniform(-np.pi, np.pi))
        out.append((ph, *render_scene(ph, rng)))
    return out


def test_matching_frames_pass_and_the_nipple_lies_on_the_apex(frames):
    for _, rgb, depth in frames:
        c = check_frame_consistency(rgb, depth, D435I, camera_extrinsics())
        assert c is not None and c.nipple_pixel is not None and c.offset <= 0.6 * ConsistencyConfig().max_nipple_offset, c


def test_the_image_of_one_scene_with_the_depth_of_another_is_refused(frames):
    ext = camera_extrinsics()
    refused, far = 0, 0
    pairs = [(i, j) for i in range(len(frames)) for j in range(len(frames)) if i != j]
    for i, j in pairs:
        gap = np.linalg.norm(frames[i][0].nipple[:2] - frames[j][0].nipple[:2])
        if gap < 0.02:  # scenes closer than 2 cm are nearly the same scene
            continue
        far += 1
        try:
            check_frame_consistency(frames[i][1], frames[j][2], D435I, ext)
        except InconsistentFrame as exc:
            refused += 1
            assert str(exc).startswith("out of distribution: ")
    # measured: 22 of 24 such pairs refused on this renderer (the rest fall back to the body test)
    assert far >= 20 and refused >= 0.8 * far, (refused, far)


@pytest.mark.parametrize("make", [
    lambda rgb: np.full_like(rgb, 128),
    lambda rgb: np.zeros_like(rgb),
    lambda rgb: np.clip(np.full(rgb.shape, 120.0) + np.random.default_rng(0).normal(0, 0.5, rgb.shape), 0, 255)
    .astype(np.uint8),
])
def test_uniform_and_texture_free_images_are_refused(frames, make):
    _, rgb, depth = frames[0]
    img = make(rgb)
    assert texture_stats(img).texture_free()
    with pytest.raises(InconsistentFrame, match="texture-free"):
        check_frame_consistency(img, depth, D435I, camera_extrinsics())
    assert not texture_stats(rgb).texture_free()


def test_no_dome_in_the_depth_leaves_the_verdict_to_the_phantom_check(frames):
    _, rgb, _ = frames[0]
    table = np.full((480, 640), 0.55, np.float32)
    assert consistency(rgb, table, D435I, camera_extrinsics()) is None


def test_a_bgr8_frame_passed_as_rgb8_is_refused_and_accepted_once_declared(frames):
    from deepmp_edge.io.inputs import check_image

    ext = camera_extrinsics()
    for _, rgb, depth in frames:
        bgr = np.ascontiguousarray(rgb[:, :, ::-1])  # what cv_bridge gives for 'bgr8'
        with pytest.raises(InconsistentFrame, match="bgr8"):
            check_frame_consistency(bgr, depth, D435I, ext)
        assert check_frame_consistency(check_image(bgr, D435I, encoding="bgr8"), depth, D435I, ext).red_blue > 1.15


def test_the_thresholds_are_the_configs(frames):
    """Every refusing threshold is read from ConsistencyConfig (PlanningConfig.consistency, recorded in
    every plan): the same matching frame is refused once its offset bound is tighter than its offset."""
    from dataclasses import replace

    from deepmp_edge.planning.config import PlanningConfig

    _, rgb, depth = frames[0]
    c = check_frame_consistency(rgb, depth, D435I, camera_extrinsics())
    assert c is not None and c.nipple_pixel is not None
    tight = replace(ConsistencyConfig(), max_nipple_offset=0.5 * c.offset)
    with pytest.raises(InconsistentFrame, match="top of the dome"):
        check_frame_consistency(rgb, depth, D435I, camera_extrinsics(), config=tight)
    with pytest.raises(InconsistentFrame, match="texture-free"):
        check_frame_consistency(rgb, depth, D435I, camera_extrinsics(), config=replace(ConsistencyConfig(), min_grey_std=1e3))
    assert PlanningConfig().to_dict()["consistency"]["max_nipple_offset"] == ConsistencyConfig().max_nipple_offset


def test_the_domes_shaded_rim_is_not_taken_for_the_areola(frames):
    """A dark patch on the dome's outline (its shading against the table), darker than the areola,
    must not be read as the nipple: with the rim band left out of the search the frame passes,
    with no band (the old search) it is refused as 'image and depth disagree'."""
    import cv2

    from deepmp_edge.planning.consistency import _dome

    _, rgb, depth = frames[0]
    ext = camera_extrinsics()
    mask = _dome(depth, D435I, ext, 0.0, ConsistencyConfig().apex_band)[0]
    contour = max(cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0], key=len)
    u, v = contour[len(contour) // 3, 0]
    shaded = rgb.copy()
    cv2.circle(shaded, (int(u), int(v)), 5, (20, 15, 15), -1)
    c = check_frame_consistency(shaded, depth, D435I, ext)
    assert c.nipple_pixel is not None and c.offset <= ConsistencyConfig().max_nipple_offset
    with pytest.raises(InconsistentFrame, match="disagree"):
        check_frame_consistency(shaded, depth, D435I, ext, config=ConsistencyConfig(rim_band=0))
