"""bench accuracy's OOD side: the Wilson interval of refusal shares and the frame gate's scoring of shared frames."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.bench.ood import gate_scores, non_phantom_frames
from deepmp_edge.bench.stats import proportion_ci


def test_wilson_interval_matches_the_closed_form_and_is_sensible_at_zero():
    z = proportion_ci(0, 82)
    assert z["share"] == 0.0 and z["lo"] == 0.0
    assert z["hi"] == pytest.approx(1.959964 ** 2 / (82 + 1.959964 ** 2), rel=1e-9)  # k = 0: z^2 / (n + z^2)
    h = proportion_ci(2, 400)
    assert h["lo"] < 0.005 < h["hi"] and 0.001 < h["lo"] and h["hi"] < 0.02
    assert proportion_ci(0, 0)["share"] is None
    with pytest.raises(ValueError):
        proportion_ci(5, 4)


def test_gate_scores_score_each_distinct_frame_once():
    calls = []

    class Gate:
        def score(self, r, d):
            calls.append(1)
            return float(r.sum())

    a, b = np.ones((2, 2, 3)), np.full((2, 2, 3), 2.0)
    da, db = np.ones((2, 2)), np.ones((2, 2))
    per, uniq = gate_scores(Gate(), [a, a, b, None], [da, da, db, None])
    assert len(calls) == 2 and sorted(uniq.tolist()) == [12.0, 24.0]
    assert per[:3].tolist() == [12.0, 12.0, 24.0] and np.isnan(per[3])


def test_non_phantom_frames_are_rgbd_pairs_and_the_look_is_checked():
    fr = non_phantom_frames(1, 3, "plain")
    assert set(fr) == {"table only", "a box", "hand-like blob"}
    rgb, depth = fr["a box"][0]
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8 and depth.shape == (480, 640)
    with pytest.raises(ValueError, match="look"):
        non_phantom_frames(1, 3, "studio")


@pytest.fixture(scope="module")
def planner():
    from deepmp_edge.planning.planner import Planner

    return Planner(threads=1)


def _scene_frame(seed: int, calibration=None):
    from deepmp_edge.core.camera import camera_extrinsics
    from deepmp_edge.sim.domain import DOMAINS
    from deepmp_edge.sim.placement import rtp_scene
    from deepmp_edge.sim.render import render

    rng = np.random.default_rng([seed, 0])
    sc = rtp_scene(rng, "A", DOMAINS["train"], camera_extrinsics(), calibration)
    fr = render(sc.phantom, rng, extrinsics=sc.true_extrinsics, clutter=list(sc.distractors), style=sc.style)
    return fr.rgb, fr.depth


def test_the_refusal_chain_names_the_stage_the_planner_refuses_at(planner):
    """frame_verdict runs Planner.perceive itself: an ordinary frame passes; a bare table is refused by
    the phantom check before the frame gate (whose score is still recorded); a camera 4 deg off its
    calibration by the camera check."""
    from deepmp_edge.bench.refusals import chain_summary, frame_verdict

    rgb, depth = _scene_frame(8140)
    ok = frame_verdict(planner, rgb, depth)
    assert ok.accepted and ok.reason == "" and ok.gate_score <= planner.frame_gate().threshold
    assert np.degrees(ok.tilt) < 1.0
    table = non_phantom_frames(1, 8141, "train")["table only"][0]
    v_table = frame_verdict(planner, *table)
    assert v_table.stage == "phantom" and v_table.gate_score > planner.frame_gate().threshold
    tilted = _scene_frame(8142, (np.radians([4.0, 0.0, 0.0]), np.zeros(3)))
    v_cam = frame_verdict(planner, *tilted)
    assert v_cam.stage == "camera" and "recalibrate" in v_cam.reason and np.degrees(v_cam.tilt) > 3.0
    s = chain_summary([ok, v_table, v_cam], planner.frame_gate().threshold)
    assert s["n"] == 3 and s["refused"]["k"] == 2 and s["by_stage"]["camera"]["k"] == 1
    assert s["gate_any"]["k"] >= 1 and s["consistency_or_gate"]["k"] == 0


def test_the_raw_chain_adds_the_camera_domain_after_the_planners_perception(planner):
    """A camera 1.5 deg off its calibration: within what the planner corrects (perceive accepts it),
    beyond what the raw networks were trained on (raw=True refuses it at 'camera domain', as
    Planner.plan(conditioning=False) does); an ordinary frame passes both ways."""
    from deepmp_edge.bench.refusals import STAGES, chain_summary, frame_verdict

    tilted = _scene_frame(95211, (np.radians([0.0, 1.5, 0.0]), np.zeros(3)))
    cond, raw = frame_verdict(planner, *tilted), frame_verdict(planner, *tilted, raw=True)
    assert cond.accepted and 1.2 < np.degrees(cond.tilt) < 1.8
    assert raw.stage == "camera domain" == STAGES[-1] and raw.reason.startswith("out of distribution for cnn_residual-rtp")
    ok = frame_verdict(planner, *_scene_frame(95212), raw=True)
    assert ok.accepted, ok.reason
    assert chain_summary([raw, ok])["by_stage"]["camera domain"]["k"] == 1


@pytest.mark.slow
def test_shift_rows_apply_the_planners_refusal_chain(tmp_path):
    """bench accuracy's held-out-domain rows: each sample goes through Planner.perceive (and the
    model's autoencoder gate); a model is within 2x or refused exactly when the mean error of the
    samples the chain accepts is at most twice its in-domain error (or none is accepted)."""
    from deepmp_edge.bench.accuracy import AccuracyOptions
    from deepmp_edge.bench.accuracy_report import _ood_markdown
    from deepmp_edge.bench.ood import shift_domain
    from deepmp_edge.bench.tables import zoo_cards
    from deepmp_edge.core.promp import ProMPConfig
    from deepmp_edge.io.zoo import ZOO_DIR
    from deepmp_edge.sim import generate

    generate("rtp-rgbd", tmp_path / "s0" / "rtp-rgbd", seed=84001, samples=3, domain="shift")
    manifest = zoo_cards(ZOO_DIR, [])
    mid = "cnn_residual-rtp"
    opts = AccuracyOptions(shift_root=str(tmp_path / "s0"), shift_samples={"rtp": 3, "wpp": 0}, threads=1)
    res = shift_domain(ZOO_DIR, tmp_path, manifest, [mid], "rtp", ProMPConfig.from_dict(manifest[mid]["promp"]),
                       {mid: {"metrics": {"overall": {"ave_ed_mm": 11.0}}}}, opts, lambda s: None)
    assert res["n"] == 3 and len(res["per_sample"]) == 3 and res["sets"][0]["seed"] == 84001
    assert res["sets"][0]["calib_rot_deg"] >= 1.5  # the shift domain's systematic calibration error
    r = res["models"][mid]
    accepted = [s for s in res["per_sample"] if s["stage"] is None and s["ae_ok"][mid]]
    assert r["refused_ci"]["k"] == 3 - len(accepted) and r["refused_ci"]["n"] == 3
    assert sum(v["k"] for v in r["refused_by_stage"].values()) == 3 - len(accepted)
    eds = [s["ed_mm"][mid] for s in accepted]
    assert r["within_2x_or_refused"] == (not eds or np.mean(eds) <= 22.0 + 1e-6)
    md = "\n".join(_ood_markdown({"shift": res}))
    assert "refusal chain" in md and mid in md
