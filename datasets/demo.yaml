# The `demo` synthetic preset (`make demo`): 12 cameras in pairs over three rings, a few hundred
# frames, 30 annotated sequences (24 words, 6 expression performances).
name: demo
dag: ../dag.yaml
params:
  capture:
    mode: synthetic
    seed: 2
    synthetic:
      studio:
        rings:
          - {elevation_deg: -20, azimuths_deg: [0]}
          - {elevation_deg: 0, azimuths_deg: [-45, -15, 15, 45]}
          - {elevation_deg: 20, azimuths_deg: [0]}
        width: 400
        height: 300
        focal_px: 1150
      script:
        fps: 25
        speech_takes: 4
        words_per_take: 6
        expression_takes: [[smile, sad, disgust], [blowcheeks, openmouth, smile]]
      board_captures: 200  # narrow lenses: the principal point needs many tilted views (docs/stages/calibrate.md)
  calibrate:
    coefficients: 4  # the synthetic lenses are k1 k2 p1 p2; narrow lenses leave k3 unobservable
  animation:
    input_noise: 2.0  # measured on the demo over 5 splits (docs/decisions.md); the default 0.5 suits fewer sequences (tiny)
