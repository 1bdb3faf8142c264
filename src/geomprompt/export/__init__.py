"""Deployment: ONNX / OpenVINO export of the prompt modules (with or without the frozen
segmenter), and :class:`~geomprompt.export.runner.GraphRunner`, which runs such a graph.

See :mod:`geomprompt.export.onnx` for the tracing-friendly wrappers and the verification, and
``geomprompt export`` (:mod:`geomprompt.export.cli`, flags from
:class:`~geomprompt.export.config.ExportConfig`); ``geomprompt predict`` is in
:mod:`geomprompt.predict`. Names are imported lazily so that ``geomprompt --help`` does not
import torch.
"""

from geomprompt.lazy import lazy_attributes

_WHERE = {
    **dict.fromkeys(
        ["PromptOnnxModel", "SegmentOnnxModel", "export_onnx", "nmf_bases_spread", "verify_onnx"],
        "onnx",
    ),
    **dict.fromkeys(["BACKENDS", "GraphRunner", "check_backend"], "runner"),
}
__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)
