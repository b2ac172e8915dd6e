# The `tiny` synthetic preset: 6 cameras, under 100 frames; what the tests run end to end.
name: tiny
dag: ../dag.yaml
params:
  capture:
    mode: synthetic
    seed: 1
    synthetic:
      studio:
        rings:
          - {elevation_deg: 0, azimuths_deg: [-30, 0, 30]}
        width: 320
        height: 240
        focal_px: 950
      script:
        fps: 25
        speech_takes: 1
        words_per_take: 3
        expression_takes: [[smile]]
        rest_frames: [3, 6]
      board_captures: 24  # of the demo's fine board: a regression check, not a calibration to trust (the demo has 200)
  calibrate:
    coefficients: 4  # the synthetic lenses are k1 k2 p1 p2; narrow lenses leave k3 unobservable
  landmark_predictor:
    min_faces: 12  # 3 annotated frames x 6 cameras (4 % of the tiny takes); the demo has some 20 frames x 12 cameras
    trainer:  # a third of the default trees for 12 training faces: 5 s of training, not 44 (and nme_io 0.020, not 0.031)
      num_trees_per_cascade_level: 100
      # and dlib's pixel pool and splits, a cascade of 12: on 12 faces the demo's larger trainer does no better
      # (held-out nme_io 0.0192 against 0.0184 at upscale 4; docs/stages/landmarks.md)
      cascade_depth: 12
      feature_pool_size: 400
      num_test_splits: 20
      oversampling_amount: 20  # dlib's: the default 80 takes 3.3 times the training, and several tests train tiny's; measured on the demo
  roi:
    size: 32
  vae:  # a small network for a short run: the test checks the plumbing, the demo the quality
    latent: 32
    width: 16
    epochs: 20
    block_frames: 10
    heldout_every: 4
  animation:
    splits: 2  # the stage's split and one more: the plumbing of the split means (the demo: 5)
  preview:  # one word, one style pair, a short viewer take: the test checks the plumbing, the demo the figures
    texts: [Italien]
    turntable_deg: 0
    viewer_frames: 40
