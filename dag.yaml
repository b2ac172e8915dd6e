# The stage graph. Each stage: `run` (module:function), inputs, sources (dataset files whose content
# enters the key), `params_model` (a pydantic model: each param's type, choices and default; a dataset
# spec overrides them and is checked against it when loaded), checks (QA thresholds), and `code` (only
# for what imports cannot show: the code digest already follows every project module the stage imports).
sources:
  label_table: datasets/visemes.yaml
benchmarks: [stages.capture.bench, stages.annotations.bench, stages.calibrate.bench, stages.landmarks.bench, stages.track.bench,
             stages.texture.bench, stages.vae.bench, stages.animation.bench]
commands: [stages.capture.cli, stages.annotations.cli, stages.calibrate.cli, stages.landmarks.cli, stages.synthesis.cli]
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
    params_model: stages.capture.params:CaptureParams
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
      capture: ["rig/**", session.json]  # session.json: the recording's units, the rig's unless rig_scale says
    sources:
      rig: {include: ["**"], optional: true}
    params_model: stages.facemodel.params:FacemodelParams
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
    params_model: stages.annotations.params:AnnotationsParams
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
    params_model: stages.calibrate.params:CalibrateParams
    code: [calibration.mrcal_solve]  # run as a script by the system interpreter (python3-mrcal), never imported
    checks:
      - {check: "rms_px < 0.5", severity: error}
      - {check: "focal_err_pct < 0.2", severity: warn, optional: true}
      - {check: "rot_err_deg < 0.05", severity: warn, optional: true}
      - {check: "trans_err_mm < 0.5", severity: warn, optional: true}
      - {check: "ray_err_deg < 0.05", severity: warn, optional: true}
  landmark_predictor:
    run: stages.landmark_predictor:run
    description: >-
      The actor-specific 68-point predictor (dlib's ERT trainer) from the recording's landmark annotations
      (landmarks/: iBUG .pts or dlib XML; for the synthetic studio, ground truth on at most 5 % of the frames),
      with its learning curve; the pretrained model where there are none.
    inputs: [capture]
    select:
      capture: ["landmarks/**"]
    sources:
      recording: {include: ["landmarks/**"], optional: true}
    params_model: stages.landmark_predictor.params:PredictorParams
    checks:
      - {check: "heldout_nme_io < 0.05", severity: warn, optional: true}
  landmarks:
    run: stages.landmarks:run
    description: >-
      68 points in every camera of every frame (HOG boxes, then boxes from the triangulated head of the frame
      before), robust multi-view triangulation, and a confidence per point and view for the tracker.
    inputs: [capture, calibrate, landmark_predictor]
    select:
      capture: [session.json, "frames/**", "ground_truth/**"]
      calibrate: [cameras.json]
    fan_out: {item: frame, chunk_size: 16, over: [capture]}
    params_model: stages.landmarks.params:LandmarksParams
    checks:
      - {check: "detect_rate > 0.9", severity: error}
      - {check: "reprojection_px < 3", severity: warn}
      - {check: "nme_io < 0.03", severity: warn, optional: true}
  track:
    run: stages.track:run
    description: >-
      Head pose (pose6) and the 15 PCA weights of every frame: Levenberg-Marquardt on Eq. 4, the landmark term
      (confidence-weighted, Huber), E_img (multi-view photometric consistency with per-camera gain, summed with each
      camera against its neutral frame; depth-tested visibility) and an L2 prior on b; each chunk registered afresh
      from the triangulated landmarks.
    inputs: [capture, calibrate, facemodel, landmarks]
    select:
      capture: [session.json, "frames/**", "ground_truth/**", "rig/**"]
      calibrate: [cameras.json]
      facemodel: [model.npz]
    sources:
      rig: {include: ["**"], optional: true}  # the face rig the ground truth was made with: metrics only
    fan_out: {item: frame, chunk_size: 16, over: [capture]}
    params_model: stages.track.params:TrackParams
    checks:
      - {check: "tracked_frac > 0.95", severity: error}
      - {check: "landmark_rmse_px < 4", severity: warn}
      - {check: "rot_err_deg < 0.3", severity: warn, optional: true}
      - {check: "trans_err_mm < 1.0", severity: warn, optional: true}
      - {check: "vertex_rmse_mm < 1.5", severity: warn, optional: true}
      - {check: "blend_rmse < 0.15", severity: warn, optional: true}
      # the landmarks and E_img disagree on the level by more than this: coarse landmarks (more clicks) or a biased E_img
      - {check: "level_shift_mm < 0.5", severity: warn, optional: true}
  texture:
    run: stages.texture:run
    description: >-
      Dynamic textures (Eq. 5): a source camera per triangle per frame by alpha-expansion on PyMaxflow (projected-area
      data term, depth-tested visibility, colour-difference seams, a temporal term against flicker), in windows of
      frames; texrecon's seam levelling; one UV texture per frame (PNG, or OpenEXR); a held-out camera's PSNR.
    inputs: [capture, calibrate, facemodel, track]
    select:
      capture: [session.json, "frames/**", "ground_truth/**"]
      calibrate: [cameras.json]
      facemodel: [model.npz]
    fan_out: {item: take, chunk_size: 1, over: [capture, track]}
    params_model: stages.texture.params:TextureParams
    checks:
      - {check: "frames > 0", severity: error}
      - {check: "label_change_frac < 0.02", severity: warn}
      - {check: "heldout_psnr_db >= 28", severity: warn, optional: true}
  roi:
    run: stages.roi:run
    description: >-
      Every textured frame cropped to facemodel's texture-space ROI (the paper's Fig. 2) and resized, with the
      frame's PCA weights from track: the training set of the vae.
    inputs: [facemodel, texture, track]
    select:
      facemodel: [model.npz]
    params_model: stages.roi.params:RoiParams
    checks:
      - {check: "frames > 0", severity: error}
  vae:
    run: stages.vae:run
    description: >-
      The neural face model (Fig. 3): a convolutional texture encoder and a fully connected bottleneck joining it with
      the 15 PCA weights into one latent per frame, texture and geometry decoders, a texture discriminator; L1 +
      adversarial + MSE + KL; held out by whole blocks of frames; checkpoints, resume, deterministic from its seed.
    inputs: [roi, texture, track, calibrate, facemodel, capture]
    select:  # roi's training set; the rest only for the report's decoded textures pasted back and rendered
      roi: [dataset.npz, roi.json]
      texture: [texture.json, "textures/**", "labels/**"]
      track: [track.json, "takes/**"]
      calibrate: [cameras.json]
      facemodel: [model.npz]
      capture: ["frames/**"]
    params_model: stages.vae.params:VAEParams
    checks:
      - {check: "diverged == 0", severity: error}
      - {check: "psnr_test_db >= 28", severity: warn}
      - {check: "pca_rmse_test < 0.3", severity: warn}
  animation:
    run: stages.animation:run
    description: >-
      The auto-regressive animation network (Fig. 4): previous latent and time-stamp, current and next label, a style
      vector per sequence; trained on the vae's latents and the annotations' segments, whole sequences held out; the
      current-label-only ablation beside it; held-out sequences decoded with their true timing, in latents and at the mouth.
    inputs: [vae, annotations, facemodel, track, capture]
    select:
      annotations: [sequences.json]
      facemodel: [model.npz]
      capture: ["ground_truth/**"]  # metrics only: what of the latents the labels cannot drive
    params_model: stages.animation.params:AnimationParams
    checks:
      - {check: "sequences_test > 0", severity: error}
      - {check: "rmse_test <= 0.35", severity: warn}
      - {check: "rmse_test < rmse_test_current_only", severity: warn, optional: true}
      - {check: "mouth_err_mm_test < mouth_err_mm_test_current_only", severity: warn, optional: true}
      - {check: "rmse_test_splits < rmse_test_current_only_splits", severity: warn, optional: true}
      - {check: "mouth_err_mm_test_splits < mouth_err_mm_test_current_only_splits", severity: warn, optional: true}
  preview:
    run: stages.preview:run
    description: >-
      A fixed script rendered after each training ("Italien", "Regen und Wind", an expression in two styles, a turntable)
      by the synthesis `facestudio animate` runs: labels -> latents -> vae decode -> ROI pasted into the actor's texture
      -> posed mesh -> OpenGL render, beside the recorded frames where the recording holds the word; the synthesis fps.
    inputs: [animation, vae, facemodel, texture, calibrate, track, annotations, capture]
    select:
      annotations: [sequences.json]
      facemodel: [model.npz]
      calibrate: [cameras.json]
      capture: [session.json, "frames/**"]
    sources:
      label_table: {include: ["**"]}
    params_model: stages.preview.params:PreviewParams
    checks:
      - {check: "clips > 0", severity: error}
      - {check: "fps >= 40", severity: warn}
