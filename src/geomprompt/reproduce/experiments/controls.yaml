# Table "Naive baselines and references": handcrafted pseudo-depth in the depth input, against
# RGB only and GeomPrompt (the two shared with the main table run once when both are planned).
description: >-
  naive depth-channel controls: luminance grey, Laplacian, Scharr and Canny against RGB only
  and GeomPrompt on both segmenters
segmenters: [dformer, geminifusion, dformerv2]   # dformerv2: when its file is given
settings:
  eval:
    examples: 4          # as in main.yaml, so shared runs are the same run
runs:
  - eval: zeros
  - eval: luminance
  - eval: laplacian
  - eval: scharr
  - eval: canny
  - train: geomprompt
  - eval: geomprompt
    prompt: geomprompt
