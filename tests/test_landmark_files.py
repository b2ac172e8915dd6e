"""Landmark annotation files: iBUG .pts and dlib XML round trips, dlib's own example file, and the errors a
technician meets, each naming the file and the problem."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import shared_dataset

from pipeline.errors import UserError
from stages.landmark_files import (
    N_POINTS,
    LandmarkAnnotation,
    check_inside,
    read_annotation_folder,
    read_dlib_xml,
    read_pts,
    write_dlib_xml,
    write_pts,
)

DLIB_XML = "training_with_face_landmarks.xml"


def _points(seed: int = 0) -> np.ndarray:
    """68 0-based points with sub-pixel parts, the first at (10.25, 20.5)."""
    points = np.random.default_rng(seed).uniform(0, 400, (N_POINTS, 2))
    points[0] = 10.25, 20.5
    return points


def _pts_text(rows: list[str]) -> str:
    return "version: 1\nn_points: 68\n{\n" + "\n".join(rows) + "\n}\n"


def _xml_box(parts: int) -> str:
    part_lines = "".join(f"      <part name='{i:02d}' x='{100 + i}' y='{50 + i}'/>\n" for i in range(parts))
    return f"    <box top='40' left='90' width='80' height='80'>\n{part_lines}    </box>\n"


def _xml(boxes: str) -> str:
    """A dlib XML of one image, a.jpg, whose first box starts on line 5."""
    head = "<?xml version='1.0' encoding='ISO-8859-1'?>\n<dataset>\n<images>\n  <image file='a.jpg'>\n"
    return f"{head}{boxes}  </image>\n</images>\n</dataset>\n"


def test_pts_round_trip_writes_one_based(tmp_path: Path):
    path = tmp_path / "face.pts"
    write_pts(path, _points())
    lines = path.read_text().splitlines()
    assert lines[:3] == ["version: 1", "n_points: 68", "{"] and lines[-1] == "}"
    assert lines[3] == "11.250 21.500"  # point 0, (10.25, 20.5) 0-based, written 1-based
    np.testing.assert_allclose(read_pts(path), _points(), atol=1e-3)


def test_pts_reads_300w_layout(tmp_path: Path):
    """300-W's own files: CRLF, a double space after n_points:, 1-based integers."""
    path = tmp_path / "indoor_001.pts"
    rows = [f"{i + 1}.000 {2 * i + 1}.000" for i in range(N_POINTS)]
    path.write_bytes(_pts_text(rows).replace("n_points: ", "n_points:  ").replace("\n", "\r\n").encode())
    points = read_pts(path)
    np.testing.assert_array_equal(points[[0, 67]], [[0, 0], [67, 134]])


def test_dlib_example_reads_every_face_inside_its_image_and_round_trips(tmp_path: Path):
    data = shared_dataset("dlib-faces-train")
    text = (data / DLIB_XML).read_text(encoding="latin-1")
    boxes = re.findall(r"<box\b[^>]*>", text)
    counted = sum("ignore='1'" not in box for box in boxes)
    stated = int(re.search(r"(\d+) face boxes", (data / "README.md").read_text()).group(1))
    assert counted == stated == 18

    annotations = read_dlib_xml(data / DLIB_XML)
    assert len(annotations) == counted
    sizes = {}
    for annotation in annotations:
        assert annotation.points.shape == (N_POINTS, 2) and annotation.source == data / DLIB_XML
        if annotation.image not in sizes:
            sizes[annotation.image] = cv2.imread(str(annotation.image)).shape[:2]
        height, width = sizes[annotation.image]
        check_inside(annotation, width, height)
    assert len(sizes) == 4
    first = annotations[0]
    assert first.image == (data / "2007_007763.jpg").resolve() and first.box == (194, 90, 37, 37)
    np.testing.assert_array_equal(first.points[:2], [[201, 107], [201, 110]])

    copy = tmp_path / "out" / "faces.xml"
    copy.parent.mkdir()
    write_dlib_xml(copy, annotations)
    again = read_dlib_xml(copy)
    assert [(a.image, a.box) for a in again] == [(a.image, a.box) for a in annotations]
    for a, b in zip(again, annotations, strict=True):
        np.testing.assert_array_equal(a.points, b.points)


def test_dlib_xml_writes_relative_paths_and_a_box_for_boxless_points(tmp_path: Path):
    (tmp_path / "images").mkdir()
    (tmp_path / "landmarks").mkdir()
    points = np.round(_points())
    annotation = LandmarkAnnotation(tmp_path / "images" / "a.jpg", points, None, tmp_path / "a.pts")
    path = tmp_path / "landmarks" / "faces.xml"
    write_dlib_xml(path, [annotation])
    assert 'file="../images/a.jpg"' in path.read_text()
    [read] = read_dlib_xml(path)
    assert read.image == (tmp_path / "images" / "a.jpg").resolve()
    low, high = points.min(0), points.max(0)
    assert read.box == (low[0], low[1], high[0] - low[0] + 1, high[1] - low[1] + 1)  # dlib counts both end pixels
    np.testing.assert_array_equal(read.points, points)


def test_dlib_loads_what_write_dlib_xml_writes(tmp_path: Path):
    dlib = pytest.importorskip("dlib")
    points = np.round(_points())
    path = tmp_path / "faces.xml"
    write_dlib_xml(path, [LandmarkAnnotation(tmp_path / "a.jpg", points, (5, 6, 300, 310), tmp_path / "a.pts")])
    [image] = dlib.image_dataset_metadata.load_image_dataset_metadata(str(path)).images
    [box] = image.boxes
    assert image.filename == "a.jpg" and (box.rect.left(), box.rect.top(), box.rect.width()) == (5, 6, 300)
    assert (box.parts["07"].x, box.parts["07"].y) == tuple(points[7].astype(int))


def test_xml_part_names_without_leading_zero_and_ignored_boxes(tmp_path: Path):
    unpadded = _xml_box(N_POINTS).replace("name='0", "name='")
    path = tmp_path / "faces.xml"
    path.write_text(_xml(unpadded + "    <box top='1' left='2' width='3' height='4' ignore='1'/>\n"))
    [annotation] = read_dlib_xml(path)
    assert annotation.points[7].tolist() == [107, 57] and annotation.box == (90, 40, 80, 80)


def test_annotation_folder_pairs_pts_with_images_and_reads_xml(tmp_path: Path):
    (tmp_path / "cam1").mkdir()
    write_pts(tmp_path / "cam1" / "0001.pts", _points())
    (tmp_path / "cam1" / "0001.JPG").touch()
    write_pts(tmp_path / "0002.pts", _points(1))
    (tmp_path / "0002.png").touch()
    (tmp_path / "faces.xml").write_text(_xml(_xml_box(N_POINTS)))
    annotations = read_annotation_folder(tmp_path)
    assert [(a.source.relative_to(tmp_path).as_posix(), a.image.name) for a in annotations] == [
        ("0002.pts", "0002.png"), ("cam1/0001.pts", "0001.JPG"), ("faces.xml", "a.jpg")]


def _error(call) -> str:
    with pytest.raises(UserError) as info:
        call()
    return str(info.value)


def test_pts_with_67_points(tmp_path: Path):
    path = tmp_path / "short.pts"
    path.write_text(_pts_text([f"{i} {i}" for i in range(67)]))
    message = _error(lambda: read_pts(path))
    assert "short.pts" in message and "found 67 points" in message and "68 are needed" in message


def test_pts_with_a_non_number_names_its_line(tmp_path: Path):
    rows = [f"{i} {i}" for i in range(N_POINTS)]
    rows[13] = "14 l4"  # a letter l typed for a one, on file line 4 + 13
    path = tmp_path / "typo.pts"
    path.write_text(_pts_text(rows))
    message = _error(lambda: read_pts(path))
    assert "typo.pts:17:" in message and "'l4' is not a number" in message


def test_pts_that_is_not_a_pts_file(tmp_path: Path):
    path = tmp_path / "notes.pts"
    path.write_text("left eye looks off\n")
    message = _error(lambda: read_pts(path))
    assert "notes.pts" in message and "not an iBUG .pts file" in message


def test_xml_box_with_5_parts_names_its_line(tmp_path: Path):
    path = tmp_path / "faces.xml"
    path.write_text(_xml(_xml_box(5)))
    message = _error(lambda: read_dlib_xml(path))
    assert "faces.xml:5:" in message and "has 5 parts; 68 are needed" in message and "'a.jpg'" in message


def test_malformed_xml_and_missing_attribute(tmp_path: Path):
    path = tmp_path / "broken.xml"
    path.write_text(_xml(_xml_box(N_POINTS)).replace("</box>", "</bx>", 1))
    assert re.search(r"broken\.xml:\d+: malformed XML: mismatched tag", _error(lambda: read_dlib_xml(path)))
    path.write_text(_xml(_xml_box(N_POINTS).replace(" width='80'", "")))
    message = _error(lambda: read_dlib_xml(path))
    assert "broken.xml:5:" in message and "no 'width' attribute" in message


def test_pts_without_its_image_in_a_folder(tmp_path: Path):
    write_pts(tmp_path / "0003.pts", _points())
    (tmp_path / "0004.png").touch()
    message = _error(lambda: read_annotation_folder(tmp_path))
    assert "0003.pts" in message and "no image beside it" in message
    assert all(name in message for name in ("0003.png", "0003.jpg", "0003.jpeg"))


def test_point_outside_the_image(tmp_path: Path):
    points = np.full((N_POINTS, 2), 100.0)
    points[30] = 640.0, 12.5
    annotation = LandmarkAnnotation(tmp_path / "0001.png", points, None, tmp_path / "0001.pts")
    check_inside(annotation, 641, 480)  # x = 640 is the centre of the last column
    message = _error(lambda: check_inside(annotation, 640, 480))
    assert "0001.pts" in message and "point 30 at (640.000, 12.500)" in message and "640x480 image" in message
