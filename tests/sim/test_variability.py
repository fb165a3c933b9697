"""Generator 2.0: demonstration variability that follows the scene, domain randomisation, the
held-out shift domain, D435i artefacts, and real-layout recordings read by the same readers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.promp import ProMPConfig, fit_weights, weights_to_trajectory
from deepmp_edge.core.robot import forward_kinematics
from deepmp_edge.sim import GENERATOR_VERSION, generate, load_dataset
from deepmp_edge.sim.demonstrations import (
    WPP_EDGE_HEIGHT,
    reach_end_posture,
    rtp_demo,
    wpp_demo,
    wpp_end_radius,
    wpp_phantom,
)
from deepmp_edge.sim.domain import DOMAINS, SHIFTED, draw_phantom, draw_scene, in_range
from deepmp_edge.sim.phantom import Phantom, edge_distance, surface_height
from deepmp_edge.sim.render import LABEL_GRIPPER, LABEL_PHANTOM, Box, RenderStyle, render

RTP = ProMPConfig.for_task("rtp")


def _scene_demos(ph: Phantom, n: int, seed: int) -> np.ndarray:
    demos = [rtp_demo(ph, np.random.default_rng([seed, k])) for k in range(n)]
    return weights_to_trajectory(fit_weights([d.q for d in demos], RTP), RTP)


def test_rtp_demo_spread_is_nonzero_and_smaller_than_the_scene_effect():
    """Two scenes, three demonstrations each: demos of one scene differ (human variability), but
    far less than the demos of two scenes do (the path follows the scene, not the noise)."""
    a = _scene_demos(Phantom(0.40, -0.15, 0.3), 3, 1)
    b = _scene_demos(Phantom(0.55, 0.06, -1.0), 3, 2)
    within = np.mean([np.mean((x[i] - x[j]) ** 2) for x in (a, b) for i in range(3) for j in range(i + 1, 3)])
    between = np.mean([np.mean((p - q) ** 2) for p in a for q in b])
    assert within > 1e-5
    assert between > 3 * within, (within, between)


def test_rtp_path_approaches_from_the_robots_side():
    """Before the final approach the contact point lies on the robot's side of the nipple (the
    hand comes in over the near edge), for phantoms in different places."""
    for k, ph in enumerate([Phantom(0.40, -0.20, 0.0), Phantom(0.56, 0.08, 1.0), Phantom(0.45, -0.03, 2.0)]):
        d = rtp_demo(ph, np.random.default_rng(k))
        p, _ = forward_kinematics(d.q[int(0.6 * len(d.q)) : int(0.85 * len(d.q))])
        side = -ph.nipple[:2] / np.linalg.norm(ph.nipple[:2])
        assert np.mean((p[:, :2] - ph.nipple[:2]) @ side) > 0.005
        # and it clears the phantom on the way
        assert np.all(p[:, 2] > surface_height(ph, p[:, 0], p[:, 1]) - d.indentation - 1e-3)
        assert d.info["finger_tilt_deg"] <= 4.0 + 1e-9


def test_wpp_starts_where_the_reach_ends_and_runs_to_the_edge():
    ph = wpp_phantom("II")
    q_reach = reach_end_posture(ph)
    starts, radii = [], []
    for k in range(4):
        d = wpp_demo(ph, 1 + k, np.random.default_rng(k))
        starts.append(d.q[0])
        assert np.max(np.abs(d.q[0] - q_reach)) < 0.3  # continuous with the reach: no unseen posture
        theta = ph.yaw + 2 * np.pi / 7 * k
        r = float(np.hypot(*(d.target[:2] - ph.nipple[:2])))
        radii.append(r / float(edge_distance(ph, theta)))
        assert abs(r - wpp_end_radius(ph, theta, WPP_EDGE_HEIGHT)) < 0.014
        assert abs(d.target[2] - ph.base_top - WPP_EDGE_HEIGHT) < 0.012  # the documented end height
    assert np.std(np.array(starts), axis=0).max() < 0.15
    assert 0.4 < np.mean(radii) < 0.95


def test_domain_draws_lie_in_their_ranges_and_shift_lies_outside_training():
    train, shift = DOMAINS["train"], DOMAINS["shift"]
    ext = camera_extrinsics()
    for name, dom in (("train", train), ("shift", shift)):
        rng = np.random.default_rng(3)
        for _ in range(25):
            ph, params = draw_phantom(rng, dom, 0.45, -0.05, 0.3)
            scene = draw_scene(rng, dom, ph, ext, params,
                               calibration=(np.array([0.0, 0.035, 0.0]), np.array([0.006, 0, 0])) if name == "shift" else None)
            for key in SHIFTED:
                value = scene.params[key]
                lo, hi = train.training_range(key)
                if name == "train":
                    assert lo - 1e-12 <= value <= hi + 1e-12 or (key == "arm_shadow" and value == 0.0), (key, value)
                else:
                    assert not (lo - 1e-12 <= value <= hi + 1e-12), (key, value, (lo, hi))
    assert in_range(0.5, ((0.0, 0.4), (0.45, 0.6))) and not in_range(0.42, ((0.0, 0.4), (0.45, 0.6)))


def test_render_style_adds_the_d435i_artefacts():
    ph = Phantom(0.46, -0.04, 0.2)
    box = Box(0.52, 0.08, 0.0, (0.06, 0.06, 0.06), (0.3, 0.3, 0.6))  # left in the image: its outer edge on the left
    plain = render(ph, np.random.default_rng(0), clutter=[box])
    styled = render(ph, np.random.default_rng(0), clutter=[box],
                    style=RenderStyle(silicone_bias=0.004, shadow_band=True, gripper=True))
    on = (plain.label == LABEL_PHANTOM) & (plain.depth > 0) & (styled.depth > 0)
    assert np.median(styled.depth[on] - plain.depth[on]) == pytest.approx(0.004, abs=1.2e-3)
    grip = styled.label == LABEL_GRIPPER
    assert grip[-5:].any() and not grip[:200].any() and np.all(styled.depth[grip] == 0)
    # the occlusion band: table pixels left of the box's near edge lose their depth
    table = plain.label == 0
    lost = table & (plain.depth > 0) & (styled.depth == 0) & ~grip
    rows, cols = np.nonzero(plain.label == 3)
    band = lost[rows.min() : rows.max() + 1, max(cols.min() - 12, 0) : cols.min()]
    assert band.mean() > 0.3


def test_lens_distortion_moves_the_image_not_the_scene():
    ph = Phantom(0.40, -0.20, 0.2)  # off the optical axis: the lens moves it
    a = render(ph, np.random.default_rng(0))
    b = render(ph, np.random.default_rng(0), style=RenderStyle(distortion=(0.08, 0.0)))
    assert np.count_nonzero(a.label != b.label) > 300
    from deepmp_edge.sim.render import distort_pixels

    corner = distort_pixels(np.array([[0.0, 0.0]]), D435I, (0.08, 0.0))[0]
    assert corner[0] < -5 and corner[1] < -5  # pincushion pushes the corners out
    # barrel/pincushion leave the image centre in place
    assert a.label[240, 320] == b.label[240, 320]


def test_generate_shift_domain_records_it_and_differs(tmp_path):
    from typer.testing import CliRunner

    from deepmp_edge.cli import app

    res = CliRunner().invoke(app, ["dataset", "generate", "rtp-rgbd", "--out", str(tmp_path / "s"), "--samples", "2",
                                   "--domain", "shift"])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "s" / "dataset.json").read_text())
    assert info["domain"] == "shift" and info["generator_version"] == GENERATOR_VERSION == "2.1"
    meta = json.loads((tmp_path / "s" / "meta" / "A_001.json").read_text())
    assert meta["domain"] == "shift" and meta["domain_params"]["calib_rot_deg"] >= 1.5
    train = generate("rtp-rgbd", tmp_path / "t", samples=2)
    assert (train / "color_img" / "A_001.png").read_bytes() != (tmp_path / "s" / "color_img" / "A_001.png").read_bytes()
    bad = CliRunner().invoke(app, ["dataset", "generate", "wpp", "--out", str(tmp_path / "x"), "--domain", "mars"])
    assert bad.exit_code == 2


def test_hand_made_real_recording_loads_with_the_same_readers(tmp_path):
    """A recording in the paper's RTP-RGBD layout, written by hand (no meta, no dataset.json,
    depth as uint16 millimetres as the RealSense saves it), loads like a generated one."""
    import cv2

    root = tmp_path / "real"
    for sub in ("color_img", "depth", "pointclouds", "trajectories"):
        (root / sub).mkdir(parents=True)
    rng = np.random.default_rng(0)
    for sid in ("A_001", "B_001"):
        cv2.imwrite(str(root / "color_img" / f"{sid}.png"), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
        np.save(root / "depth" / f"{sid}.npy", np.full((480, 640), 550, dtype=np.uint16))
        np.save(root / "pointclouds" / f"{sid}.npy", rng.random((100, 6)).astype(np.float32))
        t = np.linspace(0, 1, 50)[:, None]
        q = (1 - t) * np.zeros(7) + t * np.linspace(0.1, 0.7, 7)
        pose = np.concatenate([rng.random((50, 3)), np.tile([0, 0, 0, 1.0], (50, 1))], axis=1)
        (root / "trajectories" / f"{sid}.json").write_text(json.dumps(
            {"joint_position": q.tolist(), "base_to_eef_position": pose[:, :3].tolist(), "ee_pose_wrt_base": pose.tolist()}))
    ds = load_dataset(root, RTP)
    assert ds.kind == "rtp-rgbd" and ds.ids == ["A_001", "B_001"] and ds.meta == [None, None]
    assert ds.depth.dtype == np.float32 and np.allclose(ds.depth, 0.55)
    assert ds.groups.tolist() == ["A", "B"] and ds.weights.shape == (2, 56)
    np.testing.assert_allclose(ds.resampled[0, -1], q[-1], atol=0.02)
