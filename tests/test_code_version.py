"""A stage's code version follows what it imports (pipeline/imports.py), directly or not, and nothing else."""

from __future__ import annotations

import dataclasses
import shutil
import textwrap
from pathlib import Path

import pytest
from conftest import REPO, ran

from pipeline.dag import load_dag
from pipeline.imports import find_module, import_closure
from pipeline.keys import code_version


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))


@pytest.fixture
def package(tmp_path: Path) -> Path:
    """pkg/ with relative, function-level and parent-package imports."""
    root = tmp_path / "src"
    _write(root / "pkg" / "__init__.py", """\
        import json
        from .light import VALUE

        def lazy():
            from .heavy import thing
            return thing
        """)
    _write(root / "pkg" / "light.py", "VALUE = 1\n")
    _write(root / "pkg" / "heavy.py", "thing = 2\n")
    _write(root / "pkg" / "stage.py", """\
        from pkg.sub.util import helper

        def run(ctx):
            from ..pkg2 import other
            return helper() + other
        """)
    _write(root / "pkg" / "sub" / "__init__.py", "")
    _write(root / "pkg" / "sub" / "util.py", "from . import deep\n\ndef helper():\n    return deep.X\n")
    _write(root / "pkg" / "sub" / "deep.py", "X = 3\n")
    _write(root / "pkg" / "sub" / "table.yaml", "a: 1\n")
    _write(root / "pkg2" / "__init__.py", "other = 4\n")
    _write(root / "pkg" / "unused.py", "Z = 5\n")
    return root


def test_closure_follows_relative_nested_and_function_level_imports(package: Path):
    closure = import_closure(["pkg.stage"], [package])
    assert set(closure) == {"pkg", "pkg.light", "pkg.stage", "pkg.sub", "pkg.sub.util", "pkg.sub.deep", "pkg2"}
    # pkg is only loaded on the way to pkg.stage: its import-time statements count, its function's do not
    assert "pkg.heavy" not in closure and "pkg.unused" not in closure
    # a package imported by name counts with every statement, those in functions too
    assert "pkg.heavy" in import_closure(["pkg"], [package])


def test_closure_skips_third_party_and_excluded_packages(package: Path):
    _write(package / "pkg" / "engine_user.py", "import numpy\nfrom pipeline.errors import UserError\nimport pkg2\n")
    closure = import_closure(["pkg.engine_user"], [package], exclude=["pipeline"])
    assert set(closure) == {"pkg", "pkg.light", "pkg.engine_user", "pkg2"}
    with pytest.raises(ModuleNotFoundError, match="pkg.absent"):
        import_closure(["pkg.absent"], [package])


def test_find_module_reads_no_site_packages(package: Path):
    assert find_module("numpy", [package]) is None
    assert find_module("pkg.sub", [package]).path == package / "pkg" / "sub" / "__init__.py"


@pytest.fixture
def project_copy(tmp_path: Path):
    """The project's stage and geometry code copied into a folder of its own; the dag's stages read from it."""
    root = tmp_path / "copy"
    for folder in ("stages", "calibration"):
        shutil.copytree(REPO / folder, root / folder, ignore=shutil.ignore_patterns("__pycache__"))
    dag = load_dag(REPO / "dag.yaml")
    stages = {name: dataclasses.replace(s, code_roots=(root,)) for name, s in dag.stages.items()}
    return root, stages


def _versions(stages) -> dict[str, str]:
    return {name: code_version(s) for name, s in stages.items()}


def test_editing_an_imported_module_changes_exactly_its_importers(project_copy):
    root, stages = project_copy
    before = _versions(stages)
    # calibrate imports stages.ground_truth only through its run(); the old hand-written `code:` list missed it
    with open(root / "stages" / "ground_truth.py", "a") as f:
        f.write("\n# edited\n")
    after = _versions(stages)
    changed = {n for n in stages if before[n] != after[n]}
    # those that score against the ground truth
    assert changed == {"capture", "calibrate", "landmarks", "track", "texture", "animation"}


def test_editing_a_module_two_imports_deep_changes_the_stage(project_copy):
    root, stages = project_copy
    before = _versions(stages)
    # calibration.intrinsics is imported by calibration.solve and calibration.rig, which calibrate imports,
    # and track imports calibration.rig (world_alignment); the posing module track, texture, vae (its rendered faces),
    # animation (its mouth figure) and preview (synthesis) import
    with open(root / "calibration" / "intrinsics.py", "a") as f:
        f.write("\n# edited\n")
    after = _versions(stages)
    assert {n for n in stages if before[n] != after[n]} == {"calibrate", "track"}
    with open(root / "stages" / "facemodel" / "posing.py", "a") as f:
        f.write("\n# edited\n")
    assert {n for n in stages if after[n] != _versions(stages)[n]} == {"track", "texture", "vae", "animation", "preview"}


def test_editing_the_landmarks_stage_leaves_the_predictor_it_reads(project_copy):
    """The dlib wrappers and the predictor's params live in landmark_predictor: an edit of the landmarks stage's glue
    does not retrain the predictor (before, the predictor's closure held stages/landmarks/__init__.py). track loads
    that package on the way to LandmarksArtifact, so it counts the file too."""
    root, stages = project_copy
    before = _versions(stages)
    with open(root / "stages" / "landmarks" / "__init__.py", "a") as f:
        f.write("\n# edited\n")
    after = _versions(stages)
    assert {n for n in stages if before[n] != after[n]} == {"landmarks", "track"}
    with open(root / "stages" / "landmark_predictor" / "ert.py", "a") as f:
        f.write("\n# edited\n")
    # the dlib wrappers: the predictor, the stage, and track (LandmarksArtifact reads multiview's FrameLandmarks)
    assert {n for n in stages if after[n] != _versions(stages)[n]} == {"landmark_predictor", "landmarks", "track"}


def test_editing_a_module_no_stage_imports_changes_nothing(project_copy):
    root, stages = project_copy
    before = _versions(stages)
    for rel in ("stages/capture/cli.py", "stages/calibrate/bench.py", "stages/annotations/cli.py"):
        with open(root / rel, "a") as f:
            f.write("\n# edited\n")
    assert _versions(stages) == before


def test_a_data_file_of_an_imported_package_enters_the_digest(project_copy):
    root, stages = project_copy
    before = _versions(stages)
    (root / "stages" / "annotations" / "notes.txt").write_text("a data file the stage's package ships\n")
    after = _versions(stages)
    # animation and preview read sequences.json through stages.annotations.artifact: the package is theirs too
    assert {n for n in stages if before[n] != after[n]} == {"annotations", "animation", "preview"}


def test_code_version_reruns_the_importing_stage_end_to_end(toy):
    """Through the real command line: a module two imports deep reruns its stage and what its output feeds."""
    pkg = toy.root / "toystages"
    (pkg / "factor.py").write_text("FACTOR = 1\n")
    (pkg / "helper.py").write_text("def factor():\n    from toystages.factor import FACTOR\n    return FACTOR\n")
    (pkg / "unused.py").write_text("NOTHING = 0\n")
    square = (pkg / "square.py").read_text()
    square = square.replace("from toystages import note_execution, read_number",
                            "from toystages import note_execution, read_number\nfrom toystages.helper import factor")
    square = square.replace("value ** ctx.params['power']}", "factor() * value ** ctx.params['power']}")
    (pkg / "square.py").write_text(square)
    first = toy.run()
    assert ran(first) == {"ingest", "square", "summary", "final", "side"}
    (pkg / "unused.py").write_text("NOTHING = 1\n")
    assert ran(toy.run()) == set()
    (pkg / "factor.py").write_text("FACTOR = 3\n")
    again = toy.run()
    assert ran(again) == {"square", "summary", "final"}
    assert again["stages"]["square"]["key"] != first["stages"]["square"]["key"]
    assert again["stages"]["ingest"]["key"] == first["stages"]["ingest"]["key"]
    assert again["stages"]["side"]["key"] == first["stages"]["side"]["key"]
