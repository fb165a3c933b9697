"""``plan`` keeps its contract on every input (issue 13, F1-F7, S2, S3).

Each case asserts the exit code (0 ok, 2 bad input, 3 refused), exactly one stderr line, and
that no output file was written or replaced.
"""

from __future__ import annotations

import os
import struct
import zlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from deepmp_edge.cli import app

runner = CliRunner()
OLD = b"previous plan, must survive"


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    folder = tmp_path_factory.mktemp("contract")
    rng = np.random.default_rng(5)
    rgb, depth = render_scene(Phantom(0.43, -0.02, 0.7), rng)
    img, dep = folder / "img.png", folder / "dep.npy"
    cv2.imwrite(str(img), rgb[:, :, ::-1])
    np.save(dep, depth)
    return SimpleNamespace(dir=folder, img=img, dep=dep, rgb=rgb, depth=depth)


def plan(frame, *args, out=None):
    res = runner.invoke(app, ["plan", str(frame.img), str(frame.dep), *map(str, args)]
                        + ([] if out is None else ["--out", str(out)]))
    return res, res.stderr.strip().splitlines()


def snapshot(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def assert_failed(res, lines, code, needle, folder, before):
    assert res.exit_code == code, res.output
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert "Traceback" not in res.output
    assert snapshot(folder) == before, "a file was written, replaced or left behind"


@pytest.fixture
def work(tmp_path):
    (tmp_path / "plan.json").write_bytes(OLD)
    (tmp_path / "afile").write_bytes(b"x")
    return tmp_path


def test_f1_plot_under_a_file_is_refused_before_any_work(frame, work, monkeypatch):
    from deepmp_edge.planning import planner

    monkeypatch.setattr(planner.Planner, "__init__", lambda *a, **k: pytest.fail("worked before checking outputs"))
    before = snapshot(work)
    res, lines = plan(frame, "--plot", work / "afile" / "p.png", out=work / "plan.json")
    assert_failed(res, lines, 2, "--plot", work, before)


def test_f2_plot_and_out_the_same_path(frame, work):
    before = snapshot(work)
    res, lines = plan(frame, "--plot", work / "plan.png", out=work / "plan.png")
    assert_failed(res, lines, 2, "same file", work, before)
    res, lines = plan(frame, "--plot", work / "sub" / ".." / "plan.json", out=work / "plan.json")
    assert_failed(res, lines, 2, "--plot", work, before)  # a .json plot, and through '..' the same path


def test_f2_out_may_not_overwrite_an_input(frame, work):
    before = snapshot(work)
    res, lines = plan(frame, out=frame.dep)
    assert_failed(res, lines, 2, "input", work, before)
    assert frame.dep.stat().st_size > 1_000_000


def test_f3_a_surface_refusal_exits_3_with_one_line(frame, work, monkeypatch):
    from deepmp_edge.planning import planner

    def refuse(self, *args, **kwargs):
        raise planner.SurfaceRefusal("cnn_residual-wpp", 0.05)

    monkeypatch.setattr(planner.Planner, "plan", refuse)
    before = snapshot(work)
    res, lines = plan(frame, "--task", "wpp", "--path", "3", out=work / "plan.json")
    assert_failed(res, lines, 3, "cnn_residual-wpp", work, before)
    assert lines[0].startswith("refused:")


def test_f3_the_summary_of_a_segment_without_model_scores(frame):
    from deepmp_edge.cli.plan import _summary
    from deepmp_edge.safety import SafetyReport

    rep = SafetyReport("transfer", {}, [])
    rep.passed = True
    seg = SimpleNamespace(task="transfer", model_id="transfer", ood_score=None, ood_threshold=None, duration=1.5,
                          contact_end=np.zeros(3), safe=SimpleNamespace(report=rep, t=np.zeros(1500)))
    assert "TRANSFER plan by transfer: SAFE" in _summary(seg) and "OOD" not in _summary(seg)


@pytest.mark.parametrize("out", ["", ".", "DIR", "afile/plan.json", "missing/plan.json"])
def test_f4_out_a_directory_empty_or_under_a_file(frame, work, out):
    (work / "DIR").mkdir()
    before = snapshot(work)
    target = out if out in ("", ".") else work / out
    res, lines = plan(frame, out=target)
    assert_failed(res, lines, 2, "--out", work, before)


def test_f5_a_npy_header_claiming_a_huge_shape(frame, work):
    from numpy.lib import format as npf

    huge = work / "huge.npy"
    with open(huge, "wb") as fh:
        npf.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False, "shape": (100000, 100000)})
    before = snapshot(work)
    res = runner.invoke(app, ["plan", str(frame.img), str(huge), "--out", str(work / "plan.json")])
    assert_failed(res, res.stderr.strip().splitlines(), 2, "huge.npy", work, before)


def test_f6_threads_zero_is_a_usage_error(frame, work):
    before = snapshot(work)
    res, lines = plan(frame, "--threads", "0", out=work / "plan.json")
    assert_failed(res, lines, 2, "--threads", work, before)


def test_f7_a_huge_png_is_refused_from_its_header_without_decoding(frame, work, monkeypatch):
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    bomb = work / "bomb.png"
    bomb.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 25000, 25000, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 100_000)) + chunk(b"IEND", b""))
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded before the size check"))
    before = snapshot(work)
    res = runner.invoke(app, ["plan", str(bomb), str(frame.dep), "--out", str(work / "plan.json")])
    assert_failed(res, res.stderr.strip().splitlines(), 2, "25000x25000", work, before)


def test_a_failing_plot_after_a_successful_plan_writes_nothing(frame, work, monkeypatch):
    from deepmp_edge.planning import plot

    def broken(path, *a, **k):
        raise RuntimeError("matplotlib fell over")

    monkeypatch.setattr(plot, "plot_plan", broken)
    before = snapshot(work)
    res, lines = plan(frame, "--plot", work / "p.png", out=work / "plan.json")
    assert_failed(res, lines, 1, "internal error: RuntimeError", work, before)


def test_a_good_plan_is_written_0644_deterministically_with_its_plot(frame, tmp_path):
    os.umask(0o077)  # the mode must not depend on the caller's umask
    try:
        res, lines = plan(frame, "--plot", tmp_path / "a.png", out=tmp_path / "a.json")
        from deepmp_edge.core.robot import HOME

        res2, _ = plan(frame, "--start", ",".join(repr(float(v)) for v in HOME), out=tmp_path / "b.json")
    finally:
        os.umask(0o022)
    assert res.exit_code == 0 and res2.exit_code == 0, res.output + res2.output
    assert any("no --start" in line for line in lines) and not res2.stderr.strip()
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "a.png").stat().st_mode & 0o777 == 0o644 and (tmp_path / "a.png").stat().st_size > 10_000
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()  # HOME given = HOME default
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "a.png", "b.json"]  # no temporary left
    res, _ = plan(frame, "--timings", out=tmp_path / "c.json")
    import json

    assert "timings" in json.loads((tmp_path / "c.json").read_text())
    assert "timings" not in json.loads((tmp_path / "a.json").read_text())


def test_s2_a_plain_grey_image_with_the_real_depth_is_refused(frame, work):
    grey = work / "grey.png"
    cv2.imwrite(str(grey), np.full((480, 640, 3), 128, np.uint8))
    before = snapshot(work)
    res = runner.invoke(app, ["plan", str(grey), str(frame.dep), "--out", str(work / "plan.json")])
    assert_failed(res, res.stderr.strip().splitlines(), 3, "texture-free", work, before)


def test_s3_the_image_of_one_scene_with_the_depth_of_another_is_refused(frame, work):
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    rgb, _ = render_scene(Phantom(0.39, -0.07, 2.0), np.random.default_rng(8))  # 5.7 cm from the frame's phantom
    other = work / "other.png"
    cv2.imwrite(str(other), rgb[:, :, ::-1])
    before = snapshot(work)
    res = runner.invoke(app, ["plan", str(other), str(frame.dep), "--out", str(work / "plan.json")])
    assert_failed(res, res.stderr.strip().splitlines(), 3, "image and depth disagree", work, before)


def test_plan_writes_a_rosbag2_folder_that_verify_plan_reads(frame, work):
    pytest.importorskip("rosbags")
    before = snapshot(work)
    res, lines = plan(frame, "--format", "ros2-bag", out=work / "plan.json")  # exists: a bag folder must be new
    assert_failed(res, lines, 2, "must be new", work, before)
    res, _ = plan(frame, "--format", "ros2-bag", "--start", "0,-0.785398,0,-2.356194,0,1.570796,0.785398",
                  out=work / "bag")
    assert res.exit_code == 0, res.output
    assert (work / "bag" / "metadata.yaml").is_file() and snapshot(work) == before
    res = runner.invoke(app, ["verify-plan", str(work / "bag"), "--depth", str(frame.dep)])
    assert res.exit_code == 0, res.output


def test_a_frame_with_swapped_channels_is_refused_naming_the_encoding(frame, work):
    swapped = work / "bgr.png"
    cv2.imwrite(str(swapped), frame.rgb)  # RGB bytes written as if BGR: the file's colours are swapped
    before = snapshot(work)
    res = runner.invoke(app, ["plan", str(swapped), str(frame.dep), "--out", str(work / "plan.json")])
    assert_failed(res, res.stderr.strip().splitlines(), 3, "--encoding bgr8", work, before)
