"""Inference on a user's images, folders and videos: :class:`Pipeline` and ``geomprompt predict``.

* :mod:`geomprompt.predict.pipeline`: :class:`Pipeline` (RGB, optionally depth, in; labels out);
* :mod:`geomprompt.predict.result`: :class:`PipelineResult`, what one call returns;
* :mod:`geomprompt.predict.overlay`: :func:`palette`, :func:`colour_overlay` (with a legend);
* :mod:`geomprompt.predict.saving`: :func:`save_result` (label, overlay and prompt PNGs, json);
* :mod:`geomprompt.predict.io` and :mod:`~geomprompt.predict.sources`: reading images, depth
  maps and videos, and the inputs of ``predict`` as frame sources;
* :mod:`geomprompt.predict.cli`: the ``predict`` command (:class:`PredictConfig`).

    from geomprompt.predict import Pipeline

Names are imported lazily so that ``geomprompt --help`` does not import torch.
"""

from geomprompt.lazy import lazy_attributes

__all__ = [
    "Pipeline",
    "PipelineResult",
    "PredictConfig",
    "colour_overlay",
    "palette",
    "run_predict",
    "save_result",
]

_WHERE = {
    "Pipeline": "pipeline",
    "PipelineResult": "result",
    "colour_overlay": "overlay",
    "palette": "overlay",
    "save_result": "saving",
    "PredictConfig": "config",
    "run_predict": "cli",
}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)
