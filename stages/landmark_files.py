"""Landmark annotation files as a technician edits them: iBUG `.pts` and dlib's XML.

Points are the iBUG 300-W 68-point landmarks, held as a (68, 2) float array in the project's 0-based pixel
coordinates (the top-left pixel centre is (0, 0), docs/conventions.md).

- **iBUG `.pts`** (the 300-W format): `version: 1`, `n_points: 68`, then `x y` per point between `{` and `}`.
  300-W's coordinates are 1-based (the top-left pixel centre is (1, 1)): `read_pts` subtracts 1 and
  `write_pts` adds 1. A `.pts` holds the points of one face; its image is the file beside it with the same stem.
- **dlib XML** (imglab, dlib's `training_with_face_landmarks.xml`):
  `<dataset><images><image file=...><box top left width height><part name='00' x y/>...`. dlib's
  coordinates are 0-based already. Part names are point indices ('07' and '7' are both point 7); boxes with
  `ignore='1'` (or 'true', as dlib accepts) are skipped. dlib stores whole pixels and its loader rejects
  decimals, so `write_dlib_xml` rounds points and boxes to integers.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import UserError

N_POINTS = 68
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
BOX_ATTRIBUTES = ("left", "top", "width", "height")


@dataclass
class LandmarkAnnotation:
    image: Path  # the image the points belong to (absolute, or resolved relative to the annotation file)
    points: np.ndarray  # (68, 2) float, 0-based pixel coordinates
    box: tuple[float, float, float, float] | None  # left, top, width, height (pixels), when the file gives one
    source: Path  # the annotation file it came from (for error messages)


# --- iBUG .pts ---


def read_pts(path: Path) -> np.ndarray:
    """The 68 points of an iBUG `.pts` file, converted from its 1-based to 0-based pixel coordinates."""
    lines = _text_lines(path)
    stripped = [line.strip() for line in lines]
    if "{" not in stripped:
        raise UserError(f"{path}: not an iBUG .pts file: no '{{' line opening the points")
    open_index = stripped.index("{")
    if "}" not in stripped[open_index:]:
        raise UserError(f"{path}: not an iBUG .pts file: no '}}' line closing the points")
    close_index = stripped.index("}", open_index)

    n_points_line = next((i for i, line in enumerate(stripped[:open_index]) if line.startswith("n_points:")), None)
    if n_points_line is None:
        raise UserError(f"{path}: not an iBUG .pts file: no 'n_points:' line before '{{'")
    declared = stripped[n_points_line].removeprefix("n_points:").strip()
    if not declared.isdigit():
        raise UserError(f"{path}:{n_points_line + 1}: n_points must be a whole number, got {declared!r}")

    # Line numbers in messages are 1-based, as editors show them.
    rows = [(number, line.split()) for number, line in enumerate(stripped[open_index + 1:close_index], open_index + 2)
            if line]
    if len(rows) != N_POINTS:
        raise UserError(f"{path}: found {len(rows)} points between '{{' and '}}'; {N_POINTS} are needed "
                        f"(iBUG 300-W 68-point landmarks)")
    if int(declared) != N_POINTS:
        raise UserError(f"{path}:{n_points_line + 1}: n_points is {declared} but {N_POINTS} points follow; "
                        f"it must say {N_POINTS}")
    points = np.array([_point(path, number, values) for number, values in rows])
    return points - 1.0


def write_pts(path: Path, points: np.ndarray) -> None:
    """An iBUG `.pts` file of 0-based points, written 1-based (300-W's convention) with 3 decimals."""
    file_points = _checked_points(points) + 1.0
    body = "\n".join(f"{x:.3f} {y:.3f}" for x, y in file_points)
    path.write_text(f"version: 1\nn_points: {N_POINTS}\n{{\n{body}\n}}\n", encoding="utf-8")


def _text_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError:
        raise UserError(f"{path}: not an iBUG .pts file: not UTF-8 text") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror}") from None


def _point(path: Path, number: int, values: list[str]) -> tuple[float, float]:
    if len(values) != 2:
        raise UserError(f"{path}:{number}: expected a point 'x y', got {' '.join(values)!r}")
    x, y = (_number(value, f"{path}:{number}", "coordinate") for value in values)
    return x, y


def _number(text: str, where: str, what: str) -> float:
    """A finite float, or a UserError at `where` naming the text that is not one."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value):
        raise UserError(f"{where}: {what} {text!r} is not a number")
    return value


def _checked_points(points: np.ndarray) -> np.ndarray:
    """The points as a float array; a wrong shape or a NaN is the caller's bug, not the user's."""
    points = np.asarray(points, dtype=float)
    if points.shape != (N_POINTS, 2):
        raise ValueError(f"landmarks must be ({N_POINTS}, 2), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("landmarks must be finite")
    return points


# --- dlib XML ---


@dataclass
class _Element:
    """An XML element as the reader keeps it: attributes, the line it starts on, its children that matter."""

    attributes: dict[str, str]
    line: int
    children: list[_Element] = field(default_factory=list)


def read_dlib_xml(path: Path) -> list[LandmarkAnnotation]:
    """One annotation per box that is not ignored, in file order; image paths resolved against the XML's folder."""
    annotations = []
    for image in _parse_dlib_xml(path):
        if "file" not in image.attributes:
            raise UserError(f"{path}:{image.line}: <image> has no 'file' attribute")
        image_path = (path.parent / image.attributes["file"]).resolve()
        for box in image.children:
            if not _ignored(path, box):
                box_rect, points = _box_landmarks(path, box, image.attributes["file"])
                annotations.append(LandmarkAnnotation(image_path, points, box_rect, path))
    return annotations


def write_dlib_xml(path: Path, annotations: list[LandmarkAnnotation]) -> None:
    """A dlib XML of the annotations, grouped by image in first-seen order.

    Image paths are written relative to the XML's folder (absolute where no relative path exists, as across
    Windows drives). Points and boxes are rounded to whole pixels (dlib's loader reads integers only); an
    annotation without a box gets the box around its points, since dlib keeps parts inside a box.
    """
    dataset = ET.Element("dataset")
    images = ET.SubElement(dataset, "images")
    image_elements: dict[Path, ET.Element] = {}
    for annotation in annotations:
        if annotation.image not in image_elements:
            image_elements[annotation.image] = ET.SubElement(images, "image", file=_relative_file(path, annotation.image))
        points = np.rint(_checked_points(annotation.points)).astype(int)
        box = dict(zip(BOX_ATTRIBUTES, annotation.box if annotation.box is not None else _bounding_box(points)))
        box_element = ET.SubElement(image_elements[annotation.image], "box",  # in dlib's attribute order
                                    {name: str(int(round(box[name]))) for name in ("top", "left", "width", "height")})
        for index, (x, y) in enumerate(points):
            ET.SubElement(box_element, "part", name=f"{index:02d}", x=str(x), y=str(y))
    tree = ET.ElementTree(dataset)
    ET.indent(tree, "  ")
    tree.write(path, encoding="utf-8", xml_declaration=True)


def _parse_dlib_xml(path: Path) -> list[_Element]:
    """The <image> elements, each with its <box> children and their <part>s; expat keeps the line numbers."""
    parser = xml.parsers.expat.ParserCreate()
    images: list[_Element] = []
    open_elements: list[tuple[str, _Element]] = []  # the path from the root to the element being read

    def start(name: str, attributes: dict[str, str]) -> None:
        element = _Element(attributes, parser.CurrentLineNumber)
        if not open_elements and name != "dataset":
            raise UserError(f"{path}: not a dlib XML dataset: the root element is <{name}>, expected <dataset>")
        parent_name, parent = open_elements[-1] if open_elements else ("", None)
        if name == "image":
            images.append(element)
        elif (name, parent_name) in (("box", "image"), ("part", "box")):
            parent.children.append(element)
        elif name in ("box", "part"):
            raise UserError(f"{path}:{element.line}: <{name}> must lie inside "
                            f"<{'image' if name == 'box' else 'box'}>, not <{parent_name}>")
        open_elements.append((name, element))

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda name: open_elements.pop()
    try:
        with path.open("rb") as file:
            parser.ParseFile(file)  # bytes: expat honours the declared encoding (dlib writes ISO-8859-1)
    except xml.parsers.expat.ExpatError as exc:
        raise UserError(f"{path}:{exc.lineno}: malformed XML: {xml.parsers.expat.errors.messages[exc.code]}") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror}") from None
    return images


def _ignored(path: Path, box: _Element) -> bool:
    """dlib's `ignore` flag; it accepts 1/0 and true/false, and so does this."""
    flag = box.attributes.get("ignore", "0").strip().lower()
    if flag not in ("0", "1", "false", "true"):
        raise UserError(f"{path}:{box.line}: <box> ignore={flag!r} must be 1, 0, true or false")
    return flag in ("1", "true")


def _box_landmarks(path: Path, box: _Element, image_file: str) -> tuple[tuple[float, float, float, float], np.ndarray]:
    """A box's rectangle and its 68 points, ordered by part name."""
    where = f"{path}:{box.line}"
    missing = [name for name in BOX_ATTRIBUTES if name not in box.attributes]
    if missing:
        raise UserError(f"{where}: <box> has no {', '.join(repr(name) for name in missing)} attribute")
    left, top, width, height = (_number(box.attributes[name], where, f"<box> {name}") for name in BOX_ATTRIBUTES)

    points = np.full((N_POINTS, 2), np.nan)
    for part in box.children:
        part_where = f"{path}:{part.line}"
        missing = [name for name in ("name", "x", "y") if name not in part.attributes]
        if missing:
            raise UserError(f"{part_where}: <part> has no {', '.join(repr(name) for name in missing)} attribute")
        name = part.attributes["name"].strip()
        if not name.isdigit() or int(name) >= N_POINTS:
            raise UserError(f"{part_where}: <part> name {name!r} is not a point index 00..{N_POINTS - 1}")
        if not np.isnan(points[int(name)]).all():
            raise UserError(f"{part_where}: point {int(name)} appears twice in the box")
        points[int(name)] = [_number(part.attributes[axis], part_where, f"<part> {axis}") for axis in ("x", "y")]
    if len(box.children) != N_POINTS:
        raise UserError(f"{where}: the box in image {image_file!r} has {len(box.children)} parts; {N_POINTS} are needed "
                        f"(names 00..{N_POINTS - 1}, iBUG 300-W 68-point landmarks)")
    return (left, top, width, height), points


def _relative_file(xml_path: Path, image: Path) -> str:
    """The image as the XML names it: relative to the XML's folder where there is such a path."""
    # Both resolved, so that `..` in the written path means what it means to the file system.
    try:
        return Path(os.path.relpath(image.resolve(), xml_path.parent.resolve())).as_posix()
    except ValueError:  # another drive, on Windows
        return image.resolve().as_posix()


def _bounding_box(points: np.ndarray) -> tuple[int, int, int, int]:
    """left, top, width, height of the whole pixels the points cover; dlib's width counts both end pixels."""
    low, high = np.floor(points.min(0)).astype(int), np.ceil(points.max(0)).astype(int)
    width, height = high - low + 1
    return int(low[0]), int(low[1]), int(width), int(height)


# --- folders and checks ---


def read_annotation_folder(folder: Path) -> list[LandmarkAnnotation]:
    """Every annotation in a recording's landmarks/ folder, recursively: each `.pts` beside its image (same stem,
    .png, .jpg or .jpeg) and each `.xml` (dlib's format). Files are taken in path order."""
    if not folder.is_dir():
        raise UserError(f"{folder}: no such landmarks folder")
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    # Suffixes in any case: cameras and Windows tools write .JPG.
    images_by_stem: dict[Path, list[Path]] = {}
    for path in files:
        if path.suffix.lower() in IMAGE_SUFFIXES:
            images_by_stem.setdefault(path.with_suffix(""), []).append(path)
    annotations: list[LandmarkAnnotation] = []
    for path in files:
        if path.suffix.lower() == ".pts":
            image = _image_beside(path, images_by_stem.get(path.with_suffix(""), []))
            annotations.append(LandmarkAnnotation(image, read_pts(path), None, path))
        elif path.suffix.lower() == ".xml":
            annotations.extend(read_dlib_xml(path))
    return annotations


def _image_beside(pts_path: Path, images: list[Path]) -> Path:
    """The one image of the .pts's stem beside it (`images`, those found there)."""
    if not images:
        looked_for = ", ".join(pts_path.stem + suffix for suffix in IMAGE_SUFFIXES)
        raise UserError(f"{pts_path}: no image beside it (looked for {looked_for})")
    if len(images) > 1:
        raise UserError(f"{pts_path}: more than one image beside it ({', '.join(p.name for p in images)}); "
                        f"keep the one its points belong to")
    return images[0].resolve()


def check_inside(annotation: LandmarkAnnotation, width: int, height: int) -> None:
    """UserError naming the file when a point lies outside the image, whose pixels span [-0.5, size - 0.5]."""
    low, high = -0.5, np.array([width, height]) - 0.5
    # Written as "not inside" so that a NaN point counts as outside.
    outside = np.flatnonzero(~((annotation.points >= low) & (annotation.points <= high)).all(axis=1))
    if outside.size == 0:
        return
    index = int(outside[0])
    x, y = annotation.points[index]
    face = f" (box left={annotation.box[0]:g} top={annotation.box[1]:g})" if annotation.box else ""
    others = outside.size - 1
    more = f"; {others} other point{'s' if others > 1 else ''} outside too" if others else ""
    in_file = f", ({x + 1:.3f}, {y + 1:.3f}) as the 1-based .pts writes it" if annotation.source.suffix.lower() == ".pts" else ""
    raise UserError(f"{annotation.source}: point {index} at ({x:.3f}, {y:.3f}) (0-based pixels{in_file}) lies outside "
                    f"the {width}x{height} image {annotation.image.name}{face}, whose pixels span "
                    f"x -0.5..{width - 0.5:g}, y -0.5..{height - 0.5:g}{more}")
