# The `studio` synthetic preset: the paper's 16 camera pairs and thousands of frames (benchmarks only).
name: studio
dag: ../dag.yaml
params:
  capture:
    mode: synthetic
    seed: 3
    synthetic:
      studio:
        rings:
          - {elevation_deg: -25, azimuths_deg: [-60, -20, 20, 60]}
          - {elevation_deg: 0, azimuths_deg: [-105, -75, -45, -15, 15, 45, 75, 105]}
          - {elevation_deg: 25, azimuths_deg: [-60, -20, 20, 60]}
        width: 640
        height: 480
        focal_px: 1900
      script:
        fps: 25
        speech_takes: 12
        words_per_take: 10
        expression_takes: [[smile, sad, disgust], [blowcheeks, openmouth, smile], [sad, smile, disgust, openmouth]]
      board_captures: 200  # narrow lenses: the principal point needs many tilted views (docs/stages/calibrate.md)
  calibrate:
    coefficients: 4  # the synthetic lenses are k1 k2 p1 p2; narrow lenses leave k3 unobservable
