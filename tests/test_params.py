"""Typed stage params: a bad value in a dataset spec fails when the spec is loaded, naming file and line."""

from __future__ import annotations

import pytest
import yaml
from conftest import REPO, facestudio

from pipeline.errors import SpecError
from pipeline.spec import load_dataset


def _spec(tmp_path, params: dict) -> str:
    """The tiny preset with `params` laid over it, stage by stage."""
    path = tmp_path / "bad.yaml"
    merged = yaml.safe_load((REPO / "datasets" / "tiny.yaml").read_text())["params"]
    for stage, values in params.items():
        merged[stage] = {**merged.get(stage, {}), **values}
    text = yaml.safe_dump({"name": "bad", "dag": str(REPO / "dag.yaml"), "params": merged}, sort_keys=False)
    path.write_text(text)
    return str(path)


def _line_of(path: str, needle: str) -> int:
    return next(i for i, line in enumerate(open(path), 1) if needle in line)


def test_a_misspelt_backend_fails_at_load_with_exit_2_and_its_line(tmp_path):
    spec = _spec(tmp_path, {"calibrate": {"backend": "mrkal"}})
    proc = facestudio("status", "--dataset", spec, check=False)
    assert proc.returncode == 2
    assert f"{spec}:{_line_of(spec, 'mrkal')}:" in proc.stderr
    assert "calibrate.backend" in proc.stderr and "'opencv' or 'mrcal'" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("params, needle, message", [
    ({"calibrate": {"coefficients": 6}}, "coefficients", "calibrate.coefficients: Input should be 3, 4, 5, 8, 12 or 14"),
    ({"calibrate": {"outlier_sigma": -1}}, "outlier_sigma", "greater than or equal to 0"),
    ({"calibrate": {"refine_intrinsics": "yes please"}}, "refine_intrinsics", "valid boolean"),
    ({"annotations": {"alphabet": "arpabet"}}, "arpabet", "'disc', 'sampa' or 'ipa'"),
    ({"annotations": {"prefer": ["eaf", "docx"]}}, "docx", "annotations.prefer.1"),
    ({"facemodel": {"roi": [0.5, 0.1, 0.2, 0.9]}}, "    roi:", "must be [u0, v0, u1, v1]"),  # not the roi stage's line
    ({"facemodel": {"components": 0}}, "components", "greater than or equal to 1"),
    ({"capture": {"mode": "synthetic", "synthetic": {"studio": {"rings": [{"elevation_deg": "high"}]}}}},
     "elevation_deg", "capture.synthetic.studio.rings.0.elevation_deg"),
    ({"capture": {"synthetic": None}}, "capture:", "needs a `synthetic` recipe"),
    ({"calibrate": {"backnd": "opencv"}}, "backnd", "has no param 'backnd' (params: backend, coefficients"),
])
def test_bad_params_name_the_line_and_the_problem(tmp_path, params, needle, message):
    spec = _spec(tmp_path, params)
    with pytest.raises(SpecError) as err:
        load_dataset(tmp_path / "bad.yaml")
    assert str(err.value).startswith(f"{spec}:{_line_of(spec, needle)}:")
    assert message in str(err.value)


def test_params_carry_the_models_defaults_and_the_overrides(tmp_path):
    spec = _spec(tmp_path, {"calibrate": {"coefficients": 4, "outlier_sigma": 3}})
    params = load_dataset(tmp_path / "bad.yaml").params
    assert params["calibrate"] == {"backend": "opencv", "coefficients": 4, "outlier_sigma": 3.0, "refine_intrinsics": True,
                                   "min_views": 4, "compare_mrcal": True, "cross_validate": True}
    assert params["annotations"]["prefer"] == ["eaf", "textgrid", "csv", "tsv", "txt"]
    assert spec


def test_a_bad_default_in_dag_yaml_names_dag_yaml(toy):
    """Where dag.yaml itself gives the bad value, the error points there, not at the dataset spec."""
    (toy.root / "toystages" / "typed.py").write_text(
        "from typing import Literal\nfrom pydantic import BaseModel, ConfigDict\n\n\n"
        "class SideParams(BaseModel):\n    model_config = ConfigDict(extra='forbid')\n"
        "    colour: Literal['red', 'blue'] = 'red'\n")
    dag = yaml.safe_load((toy.root / "dag.yaml").read_text())
    dag["stages"]["side"]["params_model"] = "toystages.typed:SideParams"
    dag["stages"]["side"]["params"] = {"colour": "green"}
    toy.write_dag(dag)
    proc = toy.fs("status", "--dataset", str(toy.spec), check=False)
    dag_path = toy.root / "dag.yaml"
    assert proc.returncode == 2
    assert f"{dag_path}:{_line_of(str(dag_path), 'green')}: param side.colour" in proc.stderr
    dag["stages"]["side"]["params"] = {"colour": "blue"}
    toy.write_dag(dag)
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "params": {"side": {"colour": "pink"}}})
    proc = toy.fs("status", "--dataset", str(toy.spec), check=False)
    assert proc.returncode == 2
    assert f"{toy.spec}:{_line_of(str(toy.spec), 'pink')}: param side.colour" in proc.stderr
    dag["stages"]["side"]["params_model"] = "toystages.typed:Missing"
    toy.write_dag(dag)
    proc = toy.fs("status", "--dataset", str(toy.spec), check=False)
    assert proc.returncode == 2 and "is not a pydantic model" in proc.stderr
