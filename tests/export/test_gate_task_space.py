"""The quality gate judges the task-space metric (the contact's end error), not joint-space AveMSE,
for models trained in task space (issue 11)."""

from __future__ import annotations

from deepmp_edge.export.zoo_install import judged_in_joint_space, quality_gate


def _card(ed: float, mse: float, loss: str | None, n: int = 80) -> dict:
    card = {
        "model": "cnn_residual", "task": "rtp", "preprocess_version": 1,
        "metrics": {"overall": {"ave_ed_mm": ed, "ave_mse": mse, "n": n}},
        "ood": {"threshold": 0.01, "percentile": 99.5}, "training": {},
    }
    if loss is not None:
        card["training"]["loss_name"] = loss
    return card


def test_a_task_space_model_with_a_better_end_error_passes_despite_a_worse_joint_error():
    old = _card(17.4, 0.0027, "task")
    new = _card(9.0, 0.0040, "task")  # half the end error, 48 % more joint error (self-motion left free)
    res = quality_gate(new, old)
    assert res.passed, res.failures
    assert res.basis == "cards, AveED only"
    assert res.new["ave_mse"] == 0.0040  # still reported
    # the same numbers for a joint-space model: its own objective got worse, refused
    joint = quality_gate(_card(9.0, 0.0040, "joint"), old)
    assert not joint.passed and any("AveMSE" in f for f in joint.failures)
    assert not quality_gate(_card(9.0, 0.0040, None), old).passed  # unrecorded loss = the paper's joint loss


def test_a_task_space_model_with_a_worse_end_error_is_refused_on_the_end_error():
    old = _card(10.0, 0.0040, "task")
    res = quality_gate(_card(13.1, 0.0010, "task"), old)  # better joints, end error beyond 10 + 10 % + 2 mm
    assert not res.passed
    assert len(res.failures) == 1 and "AveED 13.1 mm" in res.failures[0]
    assert quality_gate(_card(12.9, 0.0100, "task"), old).passed  # within the end-error tolerance


def test_which_models_are_held_to_joint_space():
    assert judged_in_joint_space({}) and judged_in_joint_space({"training": {"loss_name": "joint"}})
    assert not judged_in_joint_space({"training": {"loss_name": "task"}})
