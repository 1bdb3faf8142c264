"""``geomprompt demo``: the paper's effect end to end on generated RGB-D scenes, on a CPU.

1. ``synth``: procedural indoor rooms in the SUN RGB-D layout (or ``--data DIR``: any folder in
   that layout, e.g. made by another program).
2. ``train-segmenter``: a small DFormer and a small GeminiFusion, with GT depth; then frozen.
3. The paper's experiment plan (:mod:`geomprompt.reproduce`: the ``main``, ``controls`` and
   ``recovery`` experiments) at demo scale on them: ``train`` GeomPrompt and GeomPrompt-Recovery
   (the ViT encoder is randomly initialised, no pretrained weights can be downloaded here, so the
   learning rates are about ten times the paper's); ``eval`` every depth source that needs no
   downloaded weights; ``sweep`` broken vs recovered depth for quantize, dropout and noise.
4. ``DIR/report.md`` (the tables of ``geomprompt report``, figures, commands, time) and
   ``DIR/results.json``.

Modules: :mod:`~geomprompt.demo.plan` (the sizes, the segmenters, the runs),
:mod:`~geomprompt.demo.run` (:func:`run_demo`: the runs as jobs of :mod:`geomprompt.jobs`, the
executor of ``geomprompt reproduce``, on one-thread worker processes), :mod:`~geomprompt.demo.report`
and :mod:`~geomprompt.demo.cli` (the command).
"""

from geomprompt.demo.plan import DEPTH_SOURCES, FULL, QUICK, SEGMENTERS, DemoPlan
from geomprompt.demo.run import run_demo

__all__ = ["DEPTH_SOURCES", "FULL", "QUICK", "SEGMENTERS", "DemoPlan", "run_demo"]
