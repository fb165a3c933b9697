"""The simulated datasets: demonstrations land where the ground truth says, images show it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics, project, transform_points
from deepmp_edge.sim import generate, load_dataset, sample_specs
from deepmp_edge.sim.demonstrations import RTP_REGIONS, WPP_ANGLES, WPP_CONFIGURATIONS, wpp_end_radius
from deepmp_edge.sim.generate import PAPER_SIZES, allocate
from deepmp_edge.sim.phantom import Phantom, edge_distance
from deepmp_edge.sim.teacher import JOINT_MARGIN
from deepmp_edge.core.preprocess import IMAGE_SIZE, TARGET_COLOUR
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import HOME, forward_kinematics, load_panda

RTP = ProMPConfig.for_task("rtp")
WPP = ProMPConfig.for_task("wpp")
#: Stated contact error: lateral miss <= 3 mm, indentation <= 3 mm (RTP) / 4 mm (WPP), plus the
#: nipple's curvature under a lateral miss.
RTP_CONTACT_TOL = 6e-3
WPP_CONTACT_TOL = 5e-3


@pytest.fixture(scope="module")
def rtp(tiny_rtp_dir):
    return load_dataset(tiny_rtp_dir, RTP)


@pytest.fixture(scope="module")
def wpp(tiny_wpp_dir):
    return load_dataset(tiny_wpp_dir, WPP)


def _cam_points(points: np.ndarray, meta: dict | None = None) -> np.ndarray:
    """Camera-frame points of the camera the frame was rendered from (generator 2.0 records the
    true pose in the meta; the nominal one otherwise)."""
    ext = camera_extrinsics() if meta is None else np.asarray(meta["camera"]["true_extrinsics"])
    return transform_points(np.linalg.inv(ext), np.atleast_2d(points))


def _image_pixel(point, meta: dict, intr=D435I) -> np.ndarray:
    """Where ``point`` appears in the sample's image: true camera pose, distorted lens."""
    from deepmp_edge.sim.render import distort_pixels

    return distort_pixels(project(_cam_points(point, meta), intr), intr, meta["camera"]["distortion"])[0]


def test_rtp_trajectories_start_at_home_and_end_on_the_nipple(rtp):
    lim = load_panda().limits
    for q, m in zip(rtp.trajectories, rtp.meta):
        np.testing.assert_allclose(q[0], HOME, atol=1e-7)
        assert np.all(q >= lim.lower + JOINT_MARGIN - 1e-6) and np.all(q <= lim.upper - JOINT_MARGIN + 1e-6)
        end, rot = forward_kinematics(q[-1])
        assert np.linalg.norm(end - np.asarray(m["nipple"])) < RTP_CONTACT_TOL
        np.testing.assert_allclose(end, m["contact_position"], atol=1e-5)
        # pressed into the surface, contact axis pointing down into it
        assert end[2] < m["nipple"][2]
        assert rot[2, 2] < -0.9
        assert 120 <= len(q) <= 260


def test_rtp_demonstrations_vary_in_length_and_path(rtp):
    lengths = {len(q) for q in rtp.trajectories}
    assert len(lengths) > len(rtp) // 2
    mid = np.array([forward_kinematics(q[len(q) // 2])[0] for q in rtp.trajectories])
    assert np.std(mid[:, :2], axis=0).min() > 0.01


def test_rtp_regions_and_counts_follow_the_plan(rtp):
    groups, counts = np.unique(rtp.groups, return_counts=True)
    assert groups.tolist() == ["A", "B", "C", "D"]
    assert counts.tolist() == [13, 6, 3, 2]
    for g, m in zip(rtp.groups, rtp.meta):
        reg = RTP_REGIONS[g]
        assert np.hypot(m["nipple"][0] - reg.centre[0], m["nipple"][1] - reg.centre[1]) <= reg.radius + 1e-9


def test_nipple_projects_to_the_recorded_pixel_and_is_visible_there(rtp):
    checked = 0
    for img, m in zip(rtp.images, rtp.meta):
        uv = _image_pixel(m["nipple"], m)
        np.testing.assert_allclose(uv, m["target_pixel"], atol=1e-6)
        # the calibrated (nominal) camera sees it elsewhere: the calibration error is real
        assert 0 < np.linalg.norm(uv - np.asarray(m["target_pixel_nominal"])) < 40
        if m["phantom"]["areola_contrast"] < 0.7:  # faint or no areola (one-colour silicone): nothing dark to see
            continue
        checked += 1
        u, v = np.rint(uv).astype(int)
        lum = img.astype(float).mean(axis=2)
        centre = lum[v - 2 : v + 3, u - 2 : u + 3].mean()
        # skin on a ring 4.5 cm from the nipple in the image (about 55 px at 0.5 m)
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        ring = [lum[int(v + 55 * np.sin(a)), int(u + 55 * np.cos(a))] for a in ang]
        assert centre < 0.9 * np.median(ring), (centre, np.median(ring))
    assert checked >= len(rtp) // 4


def test_depth_at_the_nipple_equals_the_rendered_distance(rtp):
    for d, m in zip(rtp.depth, rtp.meta):
        cam = _cam_points(m["nipple"], m)[0]
        u, v = np.rint(_image_pixel(m["nipple"], m)).astype(int)
        win = d[v - 1 : v + 2, u - 1 : u + 2]
        assert np.count_nonzero(win) >= 3
        sigma = 0.003 * cam[2] ** 2
        bias = m["style"]["silicone_bias"]  # the D435i reads silicone a little too far
        assert abs(np.median(win[win > 0]) - cam[2] - bias) < 4 * sigma + 1e-3


def test_depth_is_noisy_with_holes_and_table_is_flat(rtp):
    d = rtp.depth[0]
    assert 0.002 < np.mean(d == 0) < 0.1
    corner = d[:40, :40]  # table: camera 0.55 m above it
    corner = corner[corner > 0]
    assert abs(np.median(corner) - camera_extrinsics()[2, 3]) < 3e-3
    assert corner.std() > 2e-4


def test_pointcloud_is_backprojected_depth_with_colour(rtp):
    cloud = rtp.pointcloud(0)
    assert cloud.shape[1] == 6 and len(cloud) > 10000
    assert np.all((cloud[:, 3:] >= 0) & (cloud[:, 3:] <= 1))
    base = transform_points(camera_extrinsics(), cloud[:, :3].astype(float))
    assert np.percentile(base[:, 2], 50) == pytest.approx(0.0, abs=3e-3)  # mostly table
    assert base[:, 2].max() == pytest.approx(rtp.meta[0]["nipple"][2], abs=6e-3)


def test_wpp_covers_every_configuration_and_path(wpp):
    cells = {(g, p) for g, p in zip(wpp.groups, wpp.paths)}
    assert cells == {(c, p) for c in WPP_CONFIGURATIONS for p in range(1, 8)}


def test_wpp_paths_run_from_the_nipple_to_the_terminal_point(wpp):
    lim = load_panda().limits
    for q, m in zip(wpp.trajectories, wpp.meta):
        assert np.all(q >= lim.lower + JOINT_MARGIN - 1e-6) and np.all(q <= lim.upper - JOINT_MARGIN + 1e-6)
        start, _ = forward_kinematics(q[0])
        end, rot = forward_kinematics(q[-1])
        assert np.linalg.norm(start - np.asarray(m["nipple"])) < WPP_CONTACT_TOL
        assert np.linalg.norm(end - np.asarray(m["target"])) < WPP_CONTACT_TOL
        # the terminal point lies near the path's end radius (skin WPP_END_HEIGHT high), inside
        # the dome's edge, and the contact axis is tilted inwards
        ph = m["phantom"]
        phantom = Phantom.from_dict(ph)
        theta = phantom.yaw + WPP_ANGLES[m["path"] - 1]
        r = np.hypot(m["target"][0] - ph["x"], m["target"][1] - ph["y"])
        assert abs(r - wpp_end_radius(phantom, theta, m["wpp_end_height_m"])) < 0.014
        assert r < edge_distance(phantom, theta) - 0.002
        inward = np.array([ph["x"], ph["y"]]) - np.asarray(m["target"][:2])
        assert rot[:2, 2] @ inward > 0


def test_wpp_target_pixel_is_the_projected_terminal_point_and_is_drawn(wpp):
    intr = D435I.scaled(IMAGE_SIZE, IMAGE_SIZE)
    for img, uv, m in zip(wpp.images, wpp.targets, wpp.meta):
        np.testing.assert_allclose(uv, _image_pixel(m["target"], m, intr), atol=1e-4)
        u, v = np.rint(uv).astype(int)
        np.testing.assert_allclose(img[v, u], TARGET_COLOUR, atol=12)


def test_wpp_trials_of_a_path_vary_their_terminal_point():
    from deepmp_edge.sim.demonstrations import wpp_demo, wpp_phantom

    ph = wpp_phantom("I")
    demos = [wpp_demo(ph, 2, np.random.default_rng(k)) for k in range(4)]
    ends = np.array([d.target for d in demos])
    spread = np.linalg.norm(ends - ends.mean(axis=0), axis=1)
    assert 5e-4 < spread.max() < 0.03
    assert len({len(d.q) for d in demos}) > 1
    for d in demos:  # every trial starts at the nipple
        assert np.linalg.norm(d.start - ph.nipple) < WPP_CONTACT_TOL


def test_rtp_rgb_reaches_the_base_plate_corner(tiny_rgb_dir):
    ds = load_dataset(tiny_rgb_dir, RTP)
    raw = json.loads((tiny_rgb_dir / "trajectories" / f"{ds.ids[0]}.json").read_text())
    assert np.asarray(raw["joint_position"]).shape[1] == 9
    assert np.asarray(raw["transf_matrix"]).shape[1:] == (4, 4)
    for q, m in zip(ds.trajectories, ds.meta):
        np.testing.assert_allclose(q[0], HOME, atol=1e-7)
        end, _ = forward_kinematics(q[-1])
        assert np.linalg.norm(end - np.asarray(m["target"])) < RTP_CONTACT_TOL
        assert np.hypot(*(np.asarray(m["target"][:2]) - [m["phantom"]["x"], m["phantom"]["y"]])) > 0.1
    assert set(ds.groups) == {"all"}


def test_same_seed_gives_identical_files_and_another_seed_differs(tmp_path):
    a = generate("rtp-rgbd", tmp_path / "a", seed=5, samples=4)
    b = generate("rtp-rgbd", tmp_path / "b", seed=5, samples=4)
    c = generate("rtp-rgbd", tmp_path / "c", seed=6, samples=4)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 4 * 5 + 1
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "color_img" / "A_001.png").read_bytes() != (c / "color_img" / "A_001.png").read_bytes()


def test_sample_specs_spread_small_sets_over_every_group():
    assert [len(sample_specs(k)) for k in ("rtp-rgbd", "wpp", "rtp-rgb")] == [545, 868, 500]
    assert {s.group for s in sample_specs("rtp-rgbd", 4)} == {"A", "B", "C", "D"}
    assert [sum(s.group == g for s in sample_specs("rtp-rgbd")) for g in "ABCD"] == [292, 128, 73, 52]
    full = sample_specs("wpp")
    assert all(sum(s.group == c and s.path == p for s in full) == 31 for c in WPP_CONFIGURATIONS for p in range(1, 8))
    small = sample_specs("wpp", 4)
    assert {s.group for s in small} == set(WPP_CONFIGURATIONS)
    assert len({s.id for s in full}) == PAPER_SIZES["wpp"]
    assert allocate(4, [292, 128, 73, 52]) == [1, 1, 1, 1]
    for total in (10, 37, 100):
        counts = np.array(allocate(total, [292, 128, 73, 52]))
        share = total * np.array([292, 128, 73, 52]) / 545
        assert counts.sum() == total and counts.min() >= 1
        assert np.all(np.abs(counts - share) <= 1.0 + 1e-9)
    assert sum(allocate(3, [1, 1, 1, 1])) == 3


def test_generation_is_atomic(tmp_path, monkeypatch):
    import importlib

    gen = importlib.import_module("deepmp_edge.sim.generate")  # the module, not the function

    calls = {"n": 0}
    real = gen._sample

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("simulated failure")
        return real(*args, **kwargs)

    monkeypatch.setattr(gen, "_sample", failing)
    with pytest.raises(RuntimeError, match="simulated failure"):
        generate("rtp-rgb", tmp_path / "x", samples=3)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="y"):
        generate("rtp-rgb", tmp_path / "y", samples=1)
    assert (tmp_path / "y" / "keep.txt").read_text() == "x"
