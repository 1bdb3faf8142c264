# Beyond the paper: what else a user whose depth fails can do, measured beside GeomPrompt on
# each frozen segmenter. Two fine-tunings of the frozen segmenter from its own weights (a short
# schedule of ours, not a recipe of the paper): with modality dropout (the depth of half the
# training images replaced by the missing-depth input) and as an RGB-only model (depth always
# replaced). `geomprompt alternatives` then measures, on clean, missing and degraded depth, the
# frozen model with its sensor depth, zeros, GeomPrompt, Recovery and auto (default routing
# rules: no router is fitted here) beside the two fine-tuned models.
description: >-
  alternatives to GeomPrompt: modality-dropout and RGB-only fine-tunings of each frozen
  segmenter beside sensor depth, zeros, GeomPrompt, Recovery and auto, on clean, missing and
  degraded depth
runs:
  - train: geomprompt
  - train: recovery
    settings:
      method: recovery
  - train-segmenter: segmenter-modality_dropout
    settings: {modality_dropout: 0.5, epochs: 30, warmup_epochs: 3, batch_size: 2, effective_batch: 8}
  - train-segmenter: segmenter-rgb_only
    settings: {depth_input: zeros, epochs: 30, warmup_epochs: 3, batch_size: 2, effective_batch: 8}
  - alternatives: alternatives
    dropout: segmenter-modality_dropout
    rgb_only: segmenter-rgb_only
