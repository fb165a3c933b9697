"""The dataset reader: round trip of the generator, and a named refusal of every malformed input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from deepmp_edge.sim import DatasetError, load_dataset
from deepmp_edge.core.promp import ProMPConfig, fit_weights, weights_to_trajectory

RTP = ProMPConfig.for_task("rtp")
WPP = ProMPConfig.for_task("wpp")


def _copy(src: Path, dst: Path, keep: int) -> Path:
    """Copy a dataset keeping its first ``keep`` ids (all folders)."""
    ids = sorted(p.stem for p in (src / "trajectories").glob("*.json"))[:keep]
    for sub in [p for p in src.iterdir() if p.is_dir()]:
        (dst / sub.name).mkdir(parents=True)
        for f in sub.iterdir():
            if f.stem in ids:
                shutil.copy(f, dst / sub.name / f.name)
    shutil.copy(src / "dataset.json", dst / "dataset.json")
    return dst


def test_reader_round_trips_the_generator(tiny_rtp_dir):
    ds = load_dataset(tiny_rtp_dir, RTP)
    ids = sorted(p.stem for p in (tiny_rtp_dir / "trajectories").glob("*.json"))
    assert ds.ids == ids and ds.kind == "rtp-rgbd"
    for sid, q in zip(ds.ids, ds.trajectories):
        raw = json.loads((tiny_rtp_dir / "trajectories" / f"{sid}.json").read_text())
        np.testing.assert_array_equal(q, np.asarray(raw["joint_position"]))
        assert np.asarray(raw["ee_pose_wrt_base"]).shape == (len(q), 7)
    assert ds.images.dtype == np.uint8 and ds.images.shape == (24, 480, 640, 3)
    assert ds.depth.dtype == np.float32 and ds.depth.shape == (24, 480, 640)
    np.testing.assert_allclose(ds.weights, fit_weights(ds.trajectories, RTP))
    np.testing.assert_allclose(ds.resampled, weights_to_trajectory(ds.weights, RTP))
    assert ds.resampled.shape == (24, 150, 7)
    assert [g for g in ds.groups] == [i[0] for i in ds.ids]
    assert ds.targets is None and ds.paths is None
    assert ds.info["counts"] == {"A": 13, "B": 6, "C": 3, "D": 2}
    sub = ds.subset(ds.groups == "C")
    assert len(sub) == 3 and sub.images.shape[0] == 3 and set(sub.groups) == {"C"}


def test_resampled_ground_truth_is_close_to_the_raw_demo(tiny_rtp_dir):
    ds = load_dataset(tiny_rtp_dir, RTP, load_depth=False)
    assert ds.depth is None
    for q, r in zip(ds.trajectories, ds.resampled):
        np.testing.assert_allclose(r[0], q[0], atol=0.02)
        np.testing.assert_allclose(r[-1], q[-1], atol=0.02)


def test_wpp_reader_gives_targets_groups_and_paths(tiny_wpp_dir):
    ds = load_dataset(tiny_wpp_dir, WPP)
    assert ds.kind == "wpp" and ds.images.shape == (28, 256, 256, 3) and ds.depth is None
    assert ds.weights.shape == (28, 70) and ds.targets.dtype == np.float32
    for sid, g, p, t in zip(ds.ids, ds.groups, ds.paths, ds.targets):
        c, path, _ = sid.split("_")
        assert g == ["I", "II", "III", "IV"][int(c) - 1] and p == int(path)
        raw = json.loads((tiny_wpp_dir / "trajectories" / f"{sid}.json").read_text())
        np.testing.assert_allclose(t, raw["image_2d_point_resized_end"], atol=1e-5)


def test_reader_loads_a_real_style_directory_without_meta(tiny_wpp_dir, tmp_path):
    d = _copy(tiny_wpp_dir, tmp_path / "real", keep=3)
    shutil.rmtree(d / "meta")
    (d / "dataset.json").unlink()
    ds = load_dataset(d, WPP)
    assert len(ds) == 3 and ds.meta == [None] * 3 and ds.info == {}


@pytest.fixture
def small_rtp(tiny_rtp_dir, tmp_path) -> Path:
    return _copy(tiny_rtp_dir, tmp_path / "rtp", keep=2)


def _first(d: Path, sub: str, suffix: str) -> Path:
    return sorted((d / sub).glob(f"*{suffix}"))[0]


def test_missing_depth_file_is_named(small_rtp):
    f = _first(small_rtp, "depth", ".npy")
    f.unlink()
    with pytest.raises(DatasetError, match=f.name):
        load_dataset(small_rtp, RTP)


def test_image_without_trajectory_is_named(small_rtp):
    extra = small_rtp / "color_img" / "D_999.png"
    shutil.copy(_first(small_rtp, "color_img", ".png"), extra)
    with pytest.raises(DatasetError, match="D_999.png"):
        load_dataset(small_rtp, RTP)


def test_wrong_depth_shape_is_named(small_rtp):
    f = _first(small_rtp, "depth", ".npy")
    np.save(f, np.zeros((240, 320), np.float32))
    with pytest.raises(DatasetError, match=rf"{f.name}.*\(480, 640\)"):
        load_dataset(small_rtp, RTP)


def test_nan_depth_is_named(small_rtp):
    f = _first(small_rtp, "depth", ".npy")
    d = np.load(f)
    d[10, 10] = np.nan
    np.save(f, d)
    with pytest.raises(DatasetError, match=rf"{f.name}.*NaN"):
        load_dataset(small_rtp, RTP)


def test_pickled_pointcloud_is_refused_without_unpickling(small_rtp):
    f = _first(small_rtp, "pointclouds", ".npy")
    np.save(f, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DatasetError, match=rf"{f.name}.*pickle"):
        load_dataset(small_rtp, RTP)


def test_nan_in_trajectory_is_named(small_rtp):
    f = _first(small_rtp, "trajectories", ".json")
    raw = json.loads(f.read_text())
    raw["joint_position"][3][2] = float("nan")
    f.write_text(json.dumps(raw))
    with pytest.raises(DatasetError, match=rf"{f.name}.*NaN"):
        load_dataset(small_rtp, RTP)


def test_wrong_joint_count_and_bad_json_are_named(small_rtp):
    f = _first(small_rtp, "trajectories", ".json")
    raw = json.loads(f.read_text())
    raw["joint_position"] = [row[:6] for row in raw["joint_position"]]
    f.write_text(json.dumps(raw))
    with pytest.raises(DatasetError, match=rf"{f.name}.*columns"):
        load_dataset(small_rtp, RTP)
    f.write_text("{not json")
    with pytest.raises(DatasetError, match=rf"{f.name}.*JSON"):
        load_dataset(small_rtp, RTP)


def test_wrong_image_size_is_named(small_rtp):
    import cv2

    f = _first(small_rtp, "color_img", ".png")
    cv2.imwrite(str(f), np.zeros((100, 120, 3), np.uint8))
    with pytest.raises(DatasetError, match=rf"{f.name}.*640x480"):
        load_dataset(small_rtp, RTP)


def test_kind_mismatch_and_missing_folder_are_named(small_rtp):
    info = json.loads((small_rtp / "dataset.json").read_text())
    info["kind"] = "wpp"
    (small_rtp / "dataset.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="dataset.json"):
        load_dataset(small_rtp, RTP)
    shutil.rmtree(small_rtp / "trajectories")
    with pytest.raises(DatasetError, match="trajectories"):
        load_dataset(small_rtp, RTP)


def test_wpp_target_outside_the_image_is_named(tiny_wpp_dir, tmp_path):
    d = _copy(tiny_wpp_dir, tmp_path / "w", keep=2)
    f = _first(d, "trajectories", ".json")
    raw = json.loads(f.read_text())
    raw["image_2d_point_resized_end"] = [300.0, 10.0]
    f.write_text(json.dumps(raw))
    with pytest.raises(DatasetError, match=f.name):
        load_dataset(d, WPP)


def test_cli_generate_check_show(tmp_path):
    from deepmp_edge.cli import app

    runner = CliRunner()
    out = tmp_path / "ds"
    res = runner.invoke(app, ["dataset", "generate", "rtp-rgb", "--out", str(out), "--samples", "2", "--seed", "1"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["dataset", "check", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert summary["kind"] == "rtp-rgb" and summary["n_samples"] == 2
    res = runner.invoke(app, ["dataset", "show", str(out), "--out", str(tmp_path / "sheet.png")])
    assert res.exit_code == 0 and (tmp_path / "sheet.png").stat().st_size > 10_000
    res = runner.invoke(app, ["dataset", "generate", "rtp-rgb", "--out", str(out), "--samples", "1"])
    assert res.exit_code == 2
    (out / "color_img" / "001.png").unlink()
    res = runner.invoke(app, ["dataset", "check", str(out)])
    assert res.exit_code == 2 and "001.png" in res.output
