"""The landmarks stages: the pretrained model on real photos, the tiny preset end to end, multi-view checks,
the correction loop's export."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import REPO, facestudio, shared_dataset


def _iou(a, b) -> float:
    ax, ay = a[0] + a[2], a[1] + a[3]
    bx, by = b[0] + b[2], b[1] + b[3]
    inter = max(0.0, min(ax, bx) - max(a[0], b[0])) * max(0.0, min(ay, by) - max(a[1], b[1]))
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def test_pretrained_model_finds_every_annotated_face_of_dlib_faces_train(tmp_path):
    """The file's points come from the same pretrained model (its own comment says so): this checks the
    loading, the detector and the pipeline of `landmarks-images`, not the model's accuracy."""
    from stages.landmark_files import read_dlib_xml

    folder = shared_dataset("dlib-faces-train")
    annotated = read_dlib_xml(folder / "training_with_face_landmarks.xml")
    assert len(annotated) == 18
    out = tmp_path / "faces.json"
    facestudio("landmarks-images", "--out", str(out), *[str(p) for p in sorted(folder.glob("*.jpg"))])
    found = {p["file"].rsplit("/", 1)[-1]: p["faces"] for p in json.loads(out.read_text())["images"]}
    assert sum(len(f) for f in found.values()) == 18
    for a in annotated:
        face = max(found[a.image.name], key=lambda f: _iou(f["box"], a.box))
        assert _iou(face["box"], a.box) > 0.6, a.image.name
        distance = np.linalg.norm(np.array(face["points"]) - a.points, axis=1).mean()
        assert distance < 2.0, (a.image.name, distance)


def test_landmarks_images_names_an_unreadable_image(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    proc = facestudio("landmarks-images", "--out", str(tmp_path / "x.json"), str(bad), check=False)
    assert proc.returncode == 2 and "broken.png: cannot read this image" in proc.stderr


def test_tiny_preset_landmarks_end_to_end(tiny):
    from stages.landmarks.artifact import LandmarksArtifact

    predictor = json.loads((tiny.artifact("landmark_predictor") / "manifest.json").read_text())["metrics"]
    print("tiny landmark_predictor:", predictor)
    assert predictor["actor_predictor"] == 1 and predictor["annotated_faces"] == 18  # 3 frames x 6 cameras
    # measured 0.0013 / 0.018 with the faces upscaled 4 times (0.0051 / 0.046 on whole pixels)
    assert predictor["train_nme_io"] < 0.005 and predictor["heldout_nme_io"] < 0.03
    m = json.loads((tiny.artifact("landmarks") / "manifest.json").read_text())["metrics"]
    print("tiny landmarks:", m)
    assert m["detect_rate"] == 1.0 and m["triangulated_frac"] == 1.0
    assert m["reprojection_px"] < 2.0
    # trained on 12 faces of 3 frames, the actor predictor already beats the generic model on this actor
    # (measured: 0.016 against 0.079; 0.031 on whole pixels)
    assert m["nme_io"] < 0.025 and m["nme_io"] < 0.4 * m["nme_io_pretrained"]
    assert m["nme_io_triangulated"] < 0.02
    assert m["scored_camera_frames"] == m["camera_frames"] - 18  # the annotated faces are not scored
    art = LandmarksArtifact.load(tiny.artifact("landmarks"))
    session = json.loads((tiny.artifact("capture") / "session.json").read_text())
    assert art.cameras == tuple(session["cameras"]) and art.takes == session["takes"] and art.predictor == "actor"
    take = art.take("speech01")
    T, C = session["takes"]["speech01"], len(session["cameras"])
    assert take.points.shape == (T, C, 68, 2) and take.points3d.shape == (T, 68, 3) and take.confidence.shape == (T, C, 68)
    # every chunk of 16 frames starts from the detector, and follows the head after
    sources = np.array([[take.box_source_name(t, c) for c in range(C)] for t in range(T)])
    assert (sources[::16] == "hog").all()
    assert (np.delete(sources, np.s_[::16], axis=0) == "previous").all()
    assert 0.3 < take.confidence.mean() <= 1.0


def test_points_averaged_over_moved_boxes_lie_closer_to_the_face(tiny):
    """The refine passes average the actor predictor's points over boxes moved around the box (`box_samples`):
    on tiny's frames that were not annotated, against the truth, the mean of 8 is closer than the box alone."""
    import cv2

    from calibration.exports import read_cameras_json
    from stages.capture.session import Session
    from stages.ground_truth import ground_truth
    from stages.landmark_predictor.model import TrainedPredictor
    from stages.landmarks.artifact import LandmarksArtifact
    from stages.landmarks.multiview import box_offsets, boxes_from_projection, predict_averaged, project_all

    capture = tiny.artifact("capture")
    session = Session.load(capture)
    cameras = read_cameras_json(tiny.artifact("calibrate") / "cameras.json", session.cameras)
    trained_dir = tiny.artifact("landmark_predictor")
    trained = TrainedPredictor.load(trained_dir)
    actor = trained.predictor(trained_dir)
    take = "speech01"
    lm = LandmarksArtifact.load(tiny.artifact("landmarks")).take(take)
    truth = ground_truth(capture).take(take)["landmarks2d"]
    offsets = box_offsets(8, 0.03)
    assert np.array_equal(offsets[0], np.zeros(3))  # the box itself, then the moved ones
    errors = {1: [], 8: []}
    for f in range(1, len(lm.points), 4):
        boxes = boxes_from_projection(actor, project_all(cameras, lm.points3d[f]), [(c.width, c.height) for c in cameras])
        for c, camera in enumerate(session.cameras):
            if f"{take}/{camera}/{f}" in trained.annotated or not np.isfinite(boxes[c]).all():
                continue
            image = cv2.cvtColor(cv2.imread(str(capture / "frames" / take / camera / f"{f:06d}.png")), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(predict_averaged(actor, image, boxes[c], offsets[:1]),
                                          actor.predict(image, boxes[c]))
            for n in errors:
                errors[n].append(predict_averaged(actor, image, boxes[c], offsets[:n]) - truth[f, c])
    rms = {n: float(np.sqrt((np.array(e) ** 2).sum(-1).mean())) for n, e in errors.items()}
    print("tiny landmarks RMS px, the box alone and the mean of 8:", rms)
    assert rms[8] < 0.95 * rms[1]  # measured 1.91 and 1.74 px (the demo: 0.263 and 0.204)


def test_a_corrupted_camera_is_rejected_and_gets_no_confidence(tiny):
    """One camera's points replaced by noise: its views are outliers, the 3-D points stay within twice
    their clean error against the ground truth."""
    from calibration.exports import read_cameras_json
    from stages.ground_truth import ground_truth
    from stages.landmarks.artifact import LandmarksArtifact
    from stages.landmarks.multiview import _triangulate, view_confidence

    art = LandmarksArtifact.load(tiny.artifact("landmarks"))
    by_id = {c.id: c for c in read_cameras_json(tiny.artifact("calibrate") / "cameras.json")}
    cameras = [by_id[c] for c in art.cameras]
    take = art.take("speech01")
    gt = ground_truth(tiny.artifact("capture"))
    # calibrate's world is not the studio's: compare both in the first camera's frame
    true_cam = gt.cameras[art.cameras[0]]
    truth = gt.take("speech01")["landmarks3d"] @ true_cam.R.T + true_cam.t

    def error(points3d: np.ndarray, t: int) -> float:
        return float(np.linalg.norm(points3d @ cameras[0].R.T + cameras[0].t - truth[t], axis=1).mean())

    rng = np.random.default_rng(0)
    clean, corrupted, confidence = [], [], []
    for t in range(0, len(take.points), 5):
        pts = take.points[t].copy()
        clean.append(error(_triangulate(cameras, pts, 4.0).points, t))
        pts[2] = rng.uniform([0, 0], [cameras[2].width, cameras[2].height], size=(68, 2))
        tri = _triangulate(cameras, pts, 4.0)
        corrupted.append(error(tri.points, t))
        confidence.append(view_confidence(tri.points, tri.reprojection_px, tri.inliers, cameras, 2.0))
    confidence = np.array(confidence)
    print(f"3-D error clean {np.mean(clean) * 1000:.2f} mm, one camera noise {np.mean(corrupted) * 1000:.2f} mm")
    assert np.mean(clean) < 0.005  # the predictor's error (3.7 mm measured), seen from six cameras 1 m away
    assert np.mean(corrupted) < 2 * np.mean(clean)
    assert confidence[:, 2].mean() < 0.02 and confidence[:, [0, 1, 3, 4, 5]].mean() > 0.3


def test_landmarks_export_writes_the_least_confident_frames(tiny_copy, tmp_path):
    from stages.landmark_files import read_pts
    from stages.landmarks.artifact import LandmarksArtifact

    out = tmp_path / "to-correct"
    facestudio("landmarks-export", "--dataset", "datasets/tiny.yaml", "--store", str(tiny_copy.store), "--worst", "5",
               "--out", str(out))
    listing = json.loads((out / "worst.json").read_text())
    assert len(listing) == 5
    assert [r["confidence"] for r in listing] == sorted(r["confidence"] for r in listing)
    art = LandmarksArtifact.load(tiny_copy.artifact("landmarks"))
    everything = np.sort(np.concatenate([art.take(t).confidence.mean(axis=-1).ravel() for t in art.takes]))
    assert listing[-1]["confidence"] == pytest.approx(everything[4])
    for row in listing:
        image = out / row["image"]
        assert image.is_file()
        points = art.take(row["take"]).points[row["frame"], art.cameras.index(row["camera"])]
        np.testing.assert_allclose(read_pts(image.with_suffix(".pts")), points, atol=1e-3)


def _predictor_ctx(capture, out, params: dict):
    import logging

    from pipeline.context import InputArtifact, Progress, StageContext

    out.mkdir()
    return StageContext("landmark_predictor", params, {"capture": InputArtifact("capture", "k", "d", capture)}, {}, out,
                        logging.getLogger("test"), Progress())


def _annotate(folder, faces: int) -> None:
    import cv2

    from stages.landmark_files import write_pts

    rng = np.random.default_rng(1)
    for n in range(faces):
        path = folder / "take" / "cam" / f"{n:06d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), np.full((120, 160, 3), 128, np.uint8))
        write_pts(path.with_suffix(".pts"), rng.uniform(20, 100, size=(68, 2)))


def test_too_few_annotations_fall_back_or_fail_by_the_params(tmp_path):
    from pipeline.errors import UserError
    from stages.landmark_predictor import run
    from stages.landmark_predictor.model import TrainedPredictor

    capture = tmp_path / "capture"
    _annotate(capture / "landmarks", 3)
    ctx = _predictor_ctx(capture, tmp_path / "auto", {"predictor": "auto", "min_faces": 20})
    run(ctx)
    chosen = TrainedPredictor.load(ctx.out_dir)
    assert chosen.kind == "pretrained" and "3 annotated faces" in chosen.reason and ctx.metrics["annotated_faces"] == 3
    with pytest.raises(UserError, match="landmarks: 3 annotated faces, fewer than min_faces = 20: too few to train"):
        run(_predictor_ctx(capture, tmp_path / "actor", {"predictor": "actor", "min_faces": 20}))
    (capture / "landmarks" / "take" / "cam" / "000001.png").write_bytes(b"broken")
    with pytest.raises(UserError, match="000001.png: cannot decode the image that 000001.pts annotates"):
        run(_predictor_ctx(capture, tmp_path / "broken", {"predictor": "actor", "min_faces": 2}))


def test_an_upscaled_crop_samples_the_image_where_its_coordinates_say():
    """A linear ramp is reproduced exactly by bilinear resizing: the crop's value at to_crop(p) is the image's at p,
    so a prediction in the crop maps back to the right sub-pixel position (a slip of a tenth of a pixel fails here).
    A float grey image keeps the check exact; a uint8 colour one comes out grey, within the rounding."""
    from stages.landmark_predictor.ert import from_crop, to_crop, upscaled_crop

    y, x = np.mgrid[0:120, 0:160].astype(float)
    ramp = (40 + 0.9 * x + 0.6 * y).astype(np.float32)
    box = np.array([52.3, 31.8, 50.0, 50.0])
    colour, _ = upscaled_crop(np.repeat(np.rint(ramp)[..., None], 3, axis=2).astype(np.uint8), box, 4)
    assert colour.ndim == 2 and colour.dtype == np.uint8
    for upscale in (2, 4):
        crop, origin = upscaled_crop(ramp, box, upscale)
        assert crop.shape[0] == upscale * (int(np.ceil(31.8 + 50 + 7.5)) + 1 - int(np.floor(31.8 - 7.5)))
        u, v = np.meshgrid(np.arange(4, crop.shape[1] - 4, 7), np.arange(4, crop.shape[0] - 4, 5))
        xy = from_crop(np.stack([u, v], axis=-1).astype(float), origin, upscale)
        np.testing.assert_allclose(to_crop(xy, origin, upscale), np.stack([u, v], axis=-1))
        np.testing.assert_allclose(crop[v, u], 40 + 0.9 * xy[..., 0] + 0.6 * xy[..., 1], atol=1e-3)
        if upscale == 4:
            np.testing.assert_allclose(colour, crop, atol=1.5)  # two roundings and cv2's fixed-point weights


def _tiny_training_faces(tiny):
    """The tiny run's annotated faces as the trainer takes them: annotations, RGB images, points, a third held out,
    and the trainer options the tiny run trains with."""
    import cv2

    from pipeline.spec import load_dataset
    from stages.landmark_files import read_annotation_folder
    from stages.landmark_predictor.model import heldout_split
    from stages.landmark_predictor.params import PredictorParams

    annotations = read_annotation_folder(tiny.artifact("capture") / "landmarks")
    images = [np.ascontiguousarray(cv2.imread(str(a.image))[:, :, ::-1]) for a in annotations]
    points = np.stack([a.points for a in annotations])
    heldout = heldout_split([f"{a.image.parent.parent.name}/{a.image.parent.name}/{int(a.image.stem)}"
                             for a in annotations], 0.34, 0)
    tiny_params = load_dataset(REPO / "datasets" / "tiny.yaml").params["landmark_predictor"]
    return annotations, images, points, heldout, PredictorParams.model_validate(tiny_params).trainer.model_dump()


def test_the_actor_predictor_trained_on_upscaled_faces_places_points_between_pixels(tiny, tmp_path):
    """dlib holds points as whole pixels: trained and run at upscale 1 the points are integers, at 4 they fall on
    quarter pixels, and the held-out annotated faces of the tiny recording come out closer to their clicks."""
    import cv2

    from stages.landmark_predictor.ert import BoxConvention, train_actor_predictor

    annotations, images, points, heldout, options = _tiny_training_faces(tiny)
    result = {up: train_actor_predictor(images, points, heldout, options, BoxConvention(), 0, 2, up, (1.0,))
              for up in (1, 4)}
    print({up: (r.train_nme, r.heldout_nme) for up, r in result.items()})
    convention = BoxConvention()
    from stages.landmark_predictor.ert import predict_points

    face = np.flatnonzero(heldout)[0]
    whole = predict_points(result[1].model, images[face], convention.box(points[face]), 1)
    quarter = predict_points(result[4].model, images[face], convention.box(points[face]), 4)
    assert np.array_equal(whole, np.rint(whole))
    # a crop's whole pixel u is (u + 0.5) / 4 - 0.5 in the image: four phases a pixel, an eighth off the integers
    assert set(np.round(quarter % 1, 9).ravel()) == {0.125, 0.375, 0.625, 0.875}
    assert result[4].heldout_nme < 0.75 * result[1].heldout_nme
    assert result[4].train_nme < 0.5 * result[1].train_nme

    # landmarks-images with the stage's actor.dat runs it at the scale that predictor.json beside it records
    from stages.landmark_predictor.ert import FaceDetector, Predictor
    from stages.landmark_predictor.model import TrainedPredictor
    from stages.landmarks.multiview import faces_in_image

    trained_dir = tiny.artifact("landmark_predictor")
    actor = TrainedPredictor.load(trained_dir).predictor(trained_dir)
    assert actor.upscale == 4
    frame = [a for a in annotations if a.image.stem == annotations[0].image.stem and
             a.image.parent.parent == annotations[0].image.parent.parent]
    out = tmp_path / "faces.json"
    facestudio("landmarks-images", "--out", str(out), "--predictor", str(trained_dir / "actor.dat"),
               *[str(a.image) for a in frame])
    found = json.loads(out.read_text())["images"]
    assert len(found) == len(frame)
    for entry, a in zip(found, frame):
        image = np.ascontiguousarray(cv2.imread(str(a.image))[:, :, ::-1])
        expected = faces_in_image(image, FaceDetector(1, one_face=False), actor, Predictor.pretrained())
        assert len(entry["faces"]) == len(expected)
        for face, (_, _, points) in zip(entry["faces"], expected):
            np.testing.assert_allclose(face["points"], points, atol=0.006)  # the file's two decimals


def test_trainings_side_by_side_give_the_predictor_and_curve_of_trainings_one_after_another(tiny, tmp_path):
    """train_actor_predictor's trainings run in worker processes: with two workers, the final model (byte for byte),
    the learning curve and the figures are those of one worker, and the progress counts every training once."""
    from pipeline.context import Progress
    from stages.landmark_predictor.ert import BoxConvention, train_actor_predictor

    _, images, points, heldout, options = _tiny_training_faces(tiny)
    seen = {}
    results = {}
    for workers in (1, 2):
        steps = []
        progress = Progress(lambda description, done, total, steps=steps: steps.append((done, total)))
        results[workers] = train_actor_predictor(images, points, heldout, options, BoxConvention(), 0, workers, 4,
                                                 (0.5, 1.0), progress)
        results[workers].model.save(str(tmp_path / f"{workers}.dat"))
        seen[workers] = steps
    assert (tmp_path / "1.dat").read_bytes() == (tmp_path / "2.dat").read_bytes()
    assert results[1].curve == results[2].curve
    assert [row["faces"] for row in results[1].curve] == [round(0.5 * (~heldout).sum()), (~heldout).sum()]
    assert results[1].heldout_nme == results[2].heldout_nme == results[1].curve[-1]["heldout_nme"]
    assert 0 < results[1].train_nme < results[1].heldout_nme < 0.05
    assert seen[1] == seen[2] == [(0, 3), (1, 3), (2, 3), (3, 3)]  # the final one and the curve's two
