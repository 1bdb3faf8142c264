"""The pipeline's modules as onnxruntime / OpenVINO graphs (``Pipeline(backend=...)``).

The one place :mod:`geomprompt.predict` uses :mod:`geomprompt.export`: each module is exported
once, when the pipeline is built, and run by a :class:`~geomprompt.export.runner.GraphRunner`.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from torch import nn

from geomprompt import runtime

__all__ = ["build_graphs"]


def build_graphs(
    backend: str,
    device: torch.device,
    precision: str,
    modules: dict[str, nn.Module | None],
    seed: int,
    prompt_graph: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """``{"segmenter", "prompt"?, "recovery"?: runner}`` for a non-torch ``backend``; ``{}``
    for ``torch``. A runner is called with the module's tensors and returns its output.

    Args:
        backend: ``torch``, ``onnxruntime`` or ``openvino``.
        device, precision: the pipeline's (resolved); graphs run on the CPU, fp32 or bf16.
        modules: ``{"segmenter", "prompt", "recovery"}``, the latter two ``None`` when absent.
        seed: DFormer's NMF bases are fixed in the graph to the draw after
            ``torch.manual_seed(runtime.eval_seed(seed))``.
        prompt_graph: a graph file run as GeomPrompt instead of exporting ``modules["prompt"]``.
    """
    from geomprompt.export.runner import GraphRunner, check_backend

    check_backend(backend, device, precision)
    if backend == "torch":
        if prompt_graph is not None:
            raise ValueError(
                "prompt_graph (--prompt-graph) needs --backend onnxruntime or openvino"
            )
        return {}
    from geomprompt.export.onnx import PromptOnnxModel, SegmentOnnxModel

    seg = SegmentOnnxModel(None, modules["segmenter"], seed=runtime.eval_seed(seed))
    graphs: dict[str, Any] = {"segmenter": GraphRunner(seg, backend, precision)}
    prompt, recovery = modules.get("prompt"), modules.get("recovery")
    if prompt is not None or prompt_graph is not None:
        source = prompt_graph if prompt_graph is not None else PromptOnnxModel(prompt)
        graphs["prompt"] = GraphRunner(source, backend, precision)
    if recovery is not None:
        graphs["recovery"] = GraphRunner(PromptOnnxModel(recovery), backend, precision)
    return graphs
