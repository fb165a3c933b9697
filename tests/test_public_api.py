"""The public Python surface: ``from deepmp_edge import Planner`` and its few neighbours, lazily."""

import subprocess
import sys

import pytest

import deepmp_edge


def test_every_public_name_resolves_to_its_defining_module():
    from deepmp_edge.core import errors, promp, promp_config
    from deepmp_edge.planning import config as planning_config
    from deepmp_edge.planning import planner
    from deepmp_edge.safety import config

    expected = {
        "Planner": planner.Planner, "Plan": planner.Plan, "SafetyConfig": config.SafetyConfig,
        "PlanningConfig": planning_config.PlanningConfig,
        "ProMPConfig": promp_config.ProMPConfig, "DeepMPError": errors.DeepMPError,
        "InputError": errors.InputError, "Refusal": errors.Refusal,
    }
    assert set(deepmp_edge.__all__) == set(expected) | {"__version__"}
    for name, obj in expected.items():
        assert getattr(deepmp_edge, name) is obj, name
    from deepmp_edge import Planner, Refusal  # the README's form

    assert Planner is planner.Planner and Refusal is errors.Refusal
    assert promp.ProMPConfig is promp_config.ProMPConfig  # the maths module's own name for its weight space
    assert sorted(dir(deepmp_edge)) == sorted(deepmp_edge.__all__)


def test_error_classes_form_one_model():
    assert issubclass(deepmp_edge.InputError, deepmp_edge.DeepMPError)
    assert issubclass(deepmp_edge.Refusal, deepmp_edge.DeepMPError)
    assert not issubclass(deepmp_edge.Refusal, deepmp_edge.InputError)
    assert (deepmp_edge.InputError.exit_code, deepmp_edge.Refusal.exit_code) == (2, 3)


def test_unknown_names_raise_attribute_error_and_submodules_still_import():
    with pytest.raises(AttributeError, match="no attribute 'planer'"):
        deepmp_edge.planer  # noqa: B018
    from deepmp_edge import safety

    assert safety.__name__ == "deepmp_edge.safety"


def test_import_is_lazy():
    code = ("import sys, deepmp_edge\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numpy', 'onnxruntime', 'pinocchio', 'torch', 'cv2') or m.startswith('deepmp_edge.'))\n"
            "assert not heavy, heavy\n"
            "deepmp_edge.Planner\n"
            "assert 'deepmp_edge.planning.planner' in sys.modules\n"
            "print('LAZY')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "LAZY" in out.stdout


def test_py_typed_is_shipped():
    from importlib.resources import files

    assert files("deepmp_edge").joinpath("py.typed").is_file()
