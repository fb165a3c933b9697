"""``bench task``: its exam kinds and its intervals (the task-success numbers themselves are
measured by the benchmark, never asserted)."""

from __future__ import annotations

import numpy as np

from deepmp_edge.bench.task import TaskOptions, run_task, share_ci, task_markdown


def test_a_share_of_all_successes_has_a_wilson_interval_not_a_point():
    share, lo, hi = share_ci([True] * 20)
    assert share == 1.0 and hi == 1.0 and 0.80 < lo < 0.87  # Wilson: 0.839; a bootstrap says [1, 1]
    assert all(np.isnan(v) for v in share_ci([]))
    share, lo, hi = share_ci([True, False, False, False])
    assert share == 0.25 and 0.0 < lo < 0.25 < hi < 1.0


def test_exams_on_reach_scenes_are_run_and_reported_apart():
    res = run_task(TaskOptions(seed=61, rtp=1, exams=0, reach_exams=1, domain="nominal"), log=lambda *_: None)
    per = res["exam"]["per_exam"]
    assert [e["scene"] for e in per] == ["reach"]
    assert np.isnan(res["exam"]["all_seven_wpp_scenes"][0])  # no exam on the WPP set-ups
    assert res["exam"]["all_seven_reach_scenes"][0] == float(per[0]["ok"])
    md = task_markdown(res)
    assert "on reach scenes (phantom anywhere in A-D)" in md and "Wilson" in md
    assert "WPP wedges under 0.90 of their length in contact" in md
    # the robot's time: every segment, so more than its longest transfer (this scene's exam is planned)
    assert per[0]["execution_s"] > per[0]["longest_transfer_s"] > 0.0
    assert res["exam"]["execution_s_p50"][0] == per[0]["execution_s"] and "exam execution time on the robot" in md
    # what each press does to the true skin: a wedge in contact presses it, a transfer lands on it
    assert 0.5 <= res["wpp"]["max_depth_mm_max"] and 0.5 <= per[0]["transfer_max_depth_mm"]
    assert res["exam"]["transfer_max_depth_mm"] == per[0]["transfer_max_depth_mm"]
    assert "WPP wedges pressing deeper than 8 mm anywhere" in md and "transfers' deepest press" in md
    assert all(len(e["skipped"]) == 7 - e["wedges"] for e in per if "skipped" in e)
    per[0]["skipped"] = [{"path": 6, "reason": "collision: panda_rightfinger comes within 3.8 mm of the phantom"}]
    assert "- exam 0 (reach scene), path 6: collision: panda_rightfinger" in task_markdown(res)  # which exam lost which wedge
