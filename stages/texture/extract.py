"""One take's dynamic textures: camera gains, the labelling of Eq. 5 window by window, seam levelling and the
texture of every frame, and the held-out check (selection.py, synthesis.py). Pure: frames come from a
callable and textures go to one, so the stage glue does the files."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calibration.camera import Camera
from stages.facemodel.posing import posed_mesh
from stages.imaging import fit_gains
from stages.mesh_geometry import face_normals, vertex_normals
from stages.visibility import camera_view

from .params import TextureParams
from .selection import FrameTerms, TakeSelection, VertexViews, Weights, adjacency, frame_terms, label_change_frac, solve_take
from .synthesis import TexelMap, seam_error, seam_levelling, synthesize, vertex_colours

Images = list[np.ndarray | None]  # per camera (H, W, 3) float32 RGB in [0, 1]


def visible_vertices(cameras: list[Camera], world: np.ndarray, faces: np.ndarray, images: Images, min_cos: float) -> np.ndarray:
    """(C, N) which camera sees which vertex (facing, not grazing, not occluded; cameras without an image see none)."""
    normals = vertex_normals(world, faces)
    out = np.zeros((len(cameras), len(world)), bool)
    for c, cam in enumerate(cameras):
        if images[c] is not None:
            px = cam.project(world)
            out[c] = camera_view(cam, world, faces, world, normals, min_cos=min_cos, vertex_px=px, points_px=px).visible
    return out


def facing_triangles(cameras: list[Camera], world: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) the triangles whose front some camera sees (in its image, whatever may occlude them)."""
    normals = face_normals(world, faces)
    centroids = world[faces].mean(axis=1)
    out = np.zeros(len(faces), bool)
    for cam in cameras:
        px = cam.project(centroids)
        inside = (px[:, 0] >= 0) & (px[:, 0] <= cam.width - 1) & (px[:, 1] >= 0) & (px[:, 1] <= cam.height - 1)
        out |= inside & (np.einsum("ij,ij->i", normals, cam.centre - centroids) > 0)
    return out


def camera_gains(colours: np.ndarray, rounds: int = 5) -> np.ndarray:
    """Per camera and channel (C, 3), the gains that best explain vertex colours (C, N, 3) (NaN: unseen) as
    gain x a common appearance per vertex, from the vertices two or more cameras see (stages/imaging.py)."""
    seen = np.isfinite(colours[..., 0])
    return fit_gains(colours, (seen & (seen.sum(axis=0) >= 2)).astype(float), rounds)[0]


@dataclass
class TakeTextures:
    selection: TakeSelection
    gains: np.ndarray  # (C, 3)
    seam_err_before: float
    seam_err: float
    unfilled_frac: float  # of the face region's texels, those no camera textured (filled from neighbours)
    seconds: dict[str, float] = field(default_factory=dict)
    evaluation: dict[str, float] = field(default_factory=dict)  # heldout_psnr_db per method
    eye_brightness: np.ndarray | None = None  # (T,) mean texture brightness inside the eyes
    heldout_views: dict = field(default_factory=dict)  # method -> (rendered, real, mask) of the first evaluated frame
    triangles: int = 0  # that face some camera (the labelled ones; the back of the head is not)


def extract_take(cameras: list[Camera], x0: np.ndarray, basis: np.ndarray, faces: np.ndarray, texmap: TexelMap,
                 pose: np.ndarray, b: np.ndarray, tracked: np.ndarray, images_at: Callable[[int], Images],
                 p: TextureParams, write: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None],
                 heldout: int | None = None, render: Callable | None = None, eye_texels: np.ndarray | None = None,
                 progress: Callable[[str, int, int], None] | None = None) -> TakeTextures:
    """Textures of every tracked frame of one take, written window by window as the labels become final;
    texels of triangles that face a camera but that no camera sees in a frame are filled from their neighbours.
    write(t, texture, filled, labels) receives each frame's texture
    (size, size, 3) float32, its filled mask and its triangle labels. Untracked frames get no texture.
    heldout: the camera left out of the held-out check on the first eval_frames frames; render(camera, world,
    texture, filled) -> (image, mask): the textured mesh in a camera. faces are on geometric vertices
    (FaceModel.welded_faces), so the smoothness term, the vertex normals and the levelling cross UV seams; texmap
    comes from the UV-split faces, in the same face order."""
    import time

    frames = np.flatnonzero(tracked)
    # the back of the head faces no camera: leave it out of every per-frame step (the mouth's inside faces
    # the cameras, so it stays)
    full_faces, full_x0, full_basis = faces, x0, basis
    active = facing_triangles(cameras, posed_mesh(x0, basis, pose[frames[0]], b[frames[0]]), faces)
    vertex_ids, faces = np.unique(faces[active], return_inverse=True)
    faces = faces.reshape(-1, 3)
    x0, basis = x0[vertex_ids], basis[:, vertex_ids]
    face_index = np.full(len(full_faces), -1)
    face_index[active] = np.arange(int(active.sum()))
    on = face_index[texmap.face] >= 0
    texmap = TexelMap(texmap.size, texmap.rows[on], texmap.cols[on], face_index[texmap.face[on]], texmap.bary[on])
    pair_faces, edge_vertices = adjacency(faces)
    weights = Weights(p.smoothness, p.truncation, p.temporal)
    seconds = {"terms": 0.0, "solve": 0.0, "synthesis": 0.0}
    world0 = posed_mesh(x0, basis, pose[frames[0]], b[frames[0]])
    first = images_at(frames[0])
    gains = camera_gains(vertex_colours(world0, cameras, first, visible_vertices(cameras, world0, faces, first, p.min_cos)))
    evaluated = min(p.eval_frames, len(frames)) if heldout is not None else 0
    kept: dict[int, FrameTerms] = {}
    # a window's posed meshes, frames and vertex views, until textured
    window_images: dict[int, tuple[np.ndarray, Images, VertexViews]] = {}

    def terms_at(k: int) -> FrameTerms:
        t0 = time.perf_counter()
        t = frames[k]
        world, images = posed_mesh(x0, basis, pose[t], b[t]), images_at(t)
        out = frame_terms(cameras, images, gains, world, faces, edge_vertices, p.data_term, p.min_cos)
        window_images[k] = (world, images, out.vertices)
        if k < evaluated:
            kept[k] = out
        seconds["terms"] += time.perf_counter() - t0
        return out

    before, after, unfilled, eyes = [], [], [], np.full(len(pose), np.nan)
    region = np.zeros((texmap.size, texmap.size), bool)
    region[texmap.rows, texmap.cols] = True

    def texture_window(first: int, labels: np.ndarray) -> None:
        t0 = time.perf_counter()
        for k in range(first, first + len(labels)):
            world, images, views = window_images.pop(k)
            t = frames[k]
            frame_labels = labels[k - first].astype(np.int64)
            texture, filled, missing, (seam_before, seam_after) = texture_frame(
                cameras, world, faces, texmap, region, frame_labels, images, gains, p,
                level_colours(cameras, world, images, views, gains), seam_errors=True)
            before.append(seam_before)
            after.append(seam_after)
            unfilled.append(missing)
            if eye_texels is not None:
                eyes[t] = float(texture[eye_texels].mean())
            full_labels = np.full(len(full_faces), -1, np.int64)
            full_labels[active] = frame_labels
            write(int(t), texture, filled, full_labels)
        window_images.clear()  # the carried frame is textured already
        seconds["synthesis"] += time.perf_counter() - t0

    t0 = time.perf_counter()
    selection = solve_take(terms_at, len(frames), pair_faces, weights, p.window, max_sweeps=p.sweeps,
                           progress=(lambda d, n: progress("frames", d, n)) if progress else None, on_window=texture_window)
    seconds["solve"] = time.perf_counter() - t0 - seconds["terms"] - seconds["synthesis"]
    selection.energy["label_change_frac"] = label_change_frac(selection.labels)
    evaluation, heldout_views = {}, {}
    if evaluated:
        t0 = time.perf_counter()
        def render_take(camera: Camera, t: int, texture: np.ndarray, filled: np.ndarray):
            return render(camera, posed_mesh(full_x0, full_basis, pose[t], b[t]), texture, filled)  # the whole head

        evaluation, heldout_views = _heldout(cameras, x0, basis, faces, texmap, region, pose, b, frames[:evaluated],
                                             [kept[k] for k in range(evaluated)], images_at, gains, heldout, pair_faces,
                                             weights, p, render_take)
        seconds["heldout"] = time.perf_counter() - t0
    return TakeTextures(selection, gains, float(np.nanmean(before)), float(np.nanmean(after)),
                        float(np.mean(unfilled)), seconds, evaluation, eyes, heldout_views, len(faces))


def level_colours(cameras: list[Camera], world: np.ndarray, images: Images, views: VertexViews,
                  gains: np.ndarray) -> np.ndarray:
    """The vertex colours (C, N, 3) that seam levelling and the seam error compare: sampled where the frame's terms
    found each vertex visible, divided by the gains (NaN: unseen)."""
    return vertex_colours(world, cameras, images, views.visible, views.px) / gains[:, None, :]


def texture_frame(cameras: list[Camera], world: np.ndarray, faces: np.ndarray, texmap: TexelMap, region: np.ndarray,
                  labels: np.ndarray, images: Images, gains: np.ndarray, p: TextureParams, colours: np.ndarray | None,
                  seam_errors: bool = False):
    """One frame's texture from its labels: seam levelling of `colours` (level_colours; when the params ask for
    it), synthesis, holes in `region` filled. Returns the texture, its filled mask, the fraction of the region
    filled from neighbours, and with seam_errors the seam error before and after levelling (else None)."""
    corrections = errors = None
    if p.seam_levelling:
        corrections = seam_levelling(faces, labels, colours, p.seam_smoothness)
    if seam_errors:
        errors = (seam_error(faces, labels, colours), seam_error(faces, labels, colours, corrections))
    texture, filled = synthesize(texmap, world, faces, labels, cameras, images, gains, corrections)
    texture, filled, missing = fill_unseen(texture, filled, region)
    return texture, filled, missing, errors


def psnr_db(rendered: np.ndarray, real: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 1) over the mask's pixels of two RGB images in [0, 1]."""
    mse = float(((rendered[mask] - real[mask]) ** 2).mean())
    return 10 * np.log10(1.0 / max(mse, 1e-12))


def _heldout(cameras, x0, basis, faces, texmap, region, pose, b, frames, terms, images_at, gains, heldout: int,
             pair_faces, weights, p: TextureParams, render) -> tuple[dict[str, float], dict]:
    """heldout_psnr_db of the full energy and of the two baselines (argmin D; no temporal term) on `frames`:
    each labelled without camera `heldout`, textured, rendered into it (render(camera, frame, texture, filled))
    and compared with its frame; and the first frame's (rendered, real, mask) per method."""
    masked = []
    for ft in terms:
        cost = ft.cost.copy()
        cost[:, heldout] = np.inf
        masked.append(FrameTerms(cost, ft.edge_colour, ft.area_px, ft.vertices.without(heldout)))
    methods = {"expansion": ("expansion", True), "argmin": ("argmin", True), "no_temporal": ("expansion", False)}
    selections = {name: solve_take(lambda k: masked[k], len(frames), pair_faces, weights, p.window, method, temporal,
                                   p.sweeps) for name, (method, temporal) in methods.items()}
    scores: dict[str, list[float]] = {name: [] for name in methods}
    views = {}
    for k, t in enumerate(frames):  # each frame read and its vertices sampled once for the three labellings
        world = posed_mesh(x0, basis, pose[t], b[t])
        images = images_at(t)
        sources = list(images)
        sources[heldout] = None  # the held-out camera textures nothing
        colours = level_colours(cameras, world, sources, masked[k].vertices, gains) if p.seam_levelling else None
        for name, selection in selections.items():
            labels = selection.labels[k].astype(np.int64)
            texture, filled, _, _ = texture_frame(cameras, world, faces, texmap, region, labels, sources, gains, p, colours)
            rendered, mask = render(cameras[heldout], t, texture, filled)
            rendered = np.clip(rendered * gains[heldout], 0, 1)
            scores[name].append(psnr_db(rendered, images[heldout], mask))
            if k == 0:
                views[name] = (rendered, images[heldout], mask)
    out = {}
    for name, s in scores.items():  # the order of summary.json's keys as it was
        out[name] = float(np.mean(s))
        if name == "expansion":
            out["label_change_frac"] = label_change_frac(selections["expansion"].labels)
    return out, views


def fill_unseen(texture: np.ndarray, filled: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Texels inside `region` (the face's texels, (size, size) bool) that no camera textured (their triangle was
    seen by none), filled from their neighbours (OpenCV's Telea inpainting); returns the texture, the mask
    of texels holding colour, and the fraction of the region filled so."""
    import cv2

    holes = region & ~filled
    if not holes.any():
        return texture, filled, 0.0
    painted = cv2.inpaint((np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8), holes.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    result = texture.copy()
    result[holes] = painted[holes].astype(np.float32) / 255.0
    return result, filled | holes, float(holes.sum() / max(region.sum(), 1))
