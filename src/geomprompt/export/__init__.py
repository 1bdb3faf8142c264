"""Deployment: ONNX export of the prompt modules (with or without the frozen segmenter).

See :mod:`geomprompt.export.onnx` for the tracing-friendly wrappers and the verification, and
``geomprompt export`` (:mod:`geomprompt.export.cli`, flags from
:class:`~geomprompt.export.config.ExportConfig`); ``geomprompt predict`` is in
:mod:`geomprompt.predict`. Names are imported lazily so that ``geomprompt --help`` does not
import torch.
"""

from geomprompt.lazy import lazy_attributes

__all__ = ["PromptOnnxModel", "SegmentOnnxModel", "export_onnx", "nmf_bases_spread", "verify_onnx"]

__getattr__, __dir__ = lazy_attributes(__name__, dict.fromkeys(__all__, "onnx"), __all__)
