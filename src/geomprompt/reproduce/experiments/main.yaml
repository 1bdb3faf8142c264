# Table "Evaluation on DFormer and GeminiFusion": every depth source on both frozen segmenters.
# DFormer-Base: DFormer's protocol (whole image, scales 0.5..1.5 x flip); GeminiFusion MiT-B3:
# single scale, short side 480. Both are the protocols' defaults, so nothing is set for them.
description: >-
  main table: GT depth, RGB only (zeros), DA2, DA2 [Hypersim], Metric3Dv2 and GeomPrompt on
  DFormer-Base and GeminiFusion MiT-B3
segmenters: [dformer, geminifusion, dformerv2]   # dformerv2: when its file is given
settings:
  eval:
    examples: 4          # images kept for the qualitative figure
runs:
  - train: geomprompt    # the recipe's defaults: 300 epochs, effective batch 32, s 15 -> 80, EMA
  - eval: gt
  - eval: zeros
  - eval: da2            # Depth Anything V2 ViT-B (relative)
  - eval: da2-metric-indoor   # Depth Anything V2 ViT-B metric indoor (Hypersim)
  - eval: metric3d       # Metric3Dv2 ViT-S (ONNX export)
  - eval: geomprompt
    prompt: geomprompt
