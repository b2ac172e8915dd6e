# The stage graph. Each stage: `run` (module:function), inputs, sources (dataset files whose content
# enters the key), params (defaults; a dataset spec may override them), checks (QA thresholds), and
# `code` (shared modules whose source also enters the stage's code digest).
sources:
  label_table: datasets/visemes.yaml
benchmarks: [stages.capture.bench, stages.annotations.bench, stages.calibrate.bench]
commands: [stages.capture.cli, stages.annotations.cli, stages.calibrate.cli]
stages:
  capture:
    run: stages.capture:run
    description: >-
      Ingest a studio recording into the frame store (decode once, validate everything first),
      or render the synthetic studio in the studio layout and ingest that.
    sources:
      recording: {include: [session.yaml, "calib/**", "takes/**", "ground_truth/**"], optional: true}
      label_table: {include: ["**"]}
      actor_rig: {include: ["**"], optional: true}  # a supplied rig the synthetic studio renders
    params:
      mode: synthetic
      seed: 0
      decode_workers: 2
      synthetic: {}
    code: [stages.labels, stages.annotation_files, stages.ground_truth, calibration.boards, calibration.camera]
    checks:
      - {check: "cameras >= 2", severity: error}
      - {check: "frames > 0", severity: error}
      - {check: "board_gt_rms_px < 0.3", severity: warn, optional: true}
  facemodel:
    run: stages.facemodel:run
    description: >-
      The actor rig as x0 + PCA basis B (15 components by default), UVs (xatlas when the rig has none),
      the 68 landmark vertex ids, the texture-space ROI, and optionally a decimated mesh.
    inputs: [capture]
    select:
      capture: ["rig/**"]
    sources:
      rig: {include: ["**"], optional: true}
    params:
      components: 15
      rig_neutral: neutral.obj
      rig_targets: targets/*.obj
      rig_exclude: []
      rig_landmarks: []
      rig_scale: 1.0
      roi: []
      reduce_faces: 0
    code: [stages.capture.rig]
    checks:
      - {check: "explained_variance >= 0.9", severity: warn}
      - {check: "components >= 15", severity: error}
  annotations:
    run: stages.annotations:run
    description: >-
      The annotators' label tracks (ELAN, TextGrid, CSV, Audacity) as labelled sequences: phonemes
      mapped to the paper's 13 visemes and 6 expressions, frame ranges, stable sequence (style) ids.
    inputs: [capture]
    select:
      capture: [session.json, "annotations/**"]
    sources:
      recording: {include: ["annotations/**"], optional: true}
      label_table: {include: ["**"]}
    params:
      viseme_tier: phonemes
      expression_tier: expressions
      word_tier: words
      alphabet: disc
      prefer: [eaf, textgrid, csv, tsv, txt]
    code: [stages.annotation_files, stages.labels]
    checks:
      - {check: "sequences > 0", severity: error}
  calibrate:
    run: stages.calibrate:run
    description: >-
      Board detection (ChArUco or chessboard, sub-pixel), intrinsics per camera (OpenCV, 8 coefficients by
      default, outlier rejection), joint rig extrinsics (spanning tree + one robust Levenberg-Marquardt over all
      cameras and board poses), mrcal on the same detections for comparison, exports (OpenCV YAML, COLMAP, mrcal).
    inputs: [capture]
    select:
      capture: [session.json, "calib/**", "ground_truth/cameras.json", "ground_truth/board_poses.json"]
    params:
      backend: opencv
      coefficients: 8
      outlier_sigma: 4.0
      refine_intrinsics: true
      min_views: 4
      compare_mrcal: true
      cross_validate: true
    code: [calibration]
    checks:
      - {check: "rms_px < 0.5", severity: error}
      - {check: "focal_err_pct < 0.2", severity: warn, optional: true}
      - {check: "rot_err_deg < 0.05", severity: warn, optional: true}
      - {check: "trans_err_mm < 0.5", severity: warn, optional: true}
      - {check: "ray_err_deg < 0.05", severity: warn, optional: true}
