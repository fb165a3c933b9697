"""The nipple detector against the simulator's true nipple (an independent reference: the analytic
phantom), on frames of generator 2's training domain: camera jitter, lens distortion, D435i depth
artefacts, skin texture, distractors, one-colour silicone."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.bench.task import draw_task_scene
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.planning.perception import detect_nipple
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene


def _error_mm(ph, rgb, depth) -> tuple[float, float]:
    det = detect_nipple(rgb, depth, D435I, camera_extrinsics())
    return 1000 * float(np.linalg.norm(det.position[:2] - ph.nipple[:2])), 1000 * float(det.position[2] - ph.nipple[2])


def test_detection_on_training_domain_frames_is_within_the_cameras_jitter():
    """12 fresh frames: the camera's own pose jitter (0.2 deg per axis, 1 mm sd, at 0.55 m) alone
    moves a base-frame point 2-5 mm (with the true pose the detector is within 1.3 mm on 20
    frames), so p50 <= 4 mm and no frame beyond 8 mm (the colour-blob detector this replaced
    measured 6.2 mm p50 and 17 mm at worst on such frames)."""
    rng = np.random.default_rng(404)
    xy, z = zip(*(_error_mm(*draw_task_scene(rng, "train", exam=bool(i % 2))) for i in range(12)))
    assert np.median(xy) <= 4.0 and max(xy) <= 8.0, np.round(xy, 2)
    assert np.all(np.abs(z) <= 4.0), np.round(z, 2)


@pytest.mark.parametrize("contrast", [0.0, 1.0])
def test_detection_needs_no_areola_and_is_not_pulled_by_its_shading(contrast):
    """Nominal camera: the apex within 1.5 mm with or without an areola."""
    ph = Phantom(0.46, -0.06, 0.8, areola_contrast=contrast)
    xy, z = _error_mm(ph, *render_scene(ph, np.random.default_rng(9)))
    assert xy <= 1.5 and abs(z) <= 1.5, (xy, z)


def test_a_flying_pixel_above_the_apex_is_not_the_nipple():
    ph = Phantom(0.46, -0.06, 0.8)
    rgb, depth = render_scene(ph, np.random.default_rng(9))
    clean = detect_nipple(rgb, depth, D435I, camera_extrinsics()).position
    v, u = np.unravel_index(np.argmin(np.where(depth > 0, depth, np.inf)), depth.shape)
    spiked = depth.copy()
    spiked[v + 25, u + 25] = depth[v, u] - 0.03  # one pixel 3 cm nearer the camera, beside the apex
    np.testing.assert_allclose(detect_nipple(rgb, spiked, D435I, camera_extrinsics()).position, clean, atol=2e-4)
