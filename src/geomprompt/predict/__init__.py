"""Inference on a user's images, folders and videos: :class:`Pipeline` and ``geomprompt predict``.

* :mod:`geomprompt.predict.pipeline`: :class:`Pipeline` (RGB, optionally depth, in; labels out),
  :class:`PipelineResult`, :func:`save_result`;
* :mod:`geomprompt.predict.io`: reading images, depth maps and videos;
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
    "PipelineResult": "pipeline",
    "colour_overlay": "pipeline",
    "palette": "pipeline",
    "save_result": "pipeline",
    "PredictConfig": "config",
    "run_predict": "cli",
}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)
