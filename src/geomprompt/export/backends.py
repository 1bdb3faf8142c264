"""Graph backends for :class:`~geomprompt.predict.Pipeline`: the prompt modules and the frozen
segmenter as onnxruntime or OpenVINO graphs, called with torch tensors.

``Pipeline(..., backend="onnxruntime" | "openvino")`` runs three graphs instead of the PyTorch
modules (each exported once, when the pipeline is built, through the wrappers of
:mod:`geomprompt.export.onnx`): GeomPrompt ``rgb -> prompt``, Recovery ``rgb, depth (0..255) ->
prompt`` and the segmenter ``rgb, prompt -> logits`` with DFormer's NMF bases fixed to the draw
the PyTorch pipeline makes after ``torch.manual_seed(12345 + seed)``, so all backends give the same
labels. A prebuilt graph (e.g. the INT8 IR of ``geomprompt export --format openvino --quantize
int8``) can replace the exported prompt graph.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["BACKENDS", "GraphRunner", "check_backend"]

#: ``--backend`` values.
BACKENDS: tuple[str, ...] = ("torch", "onnxruntime", "openvino")


def check_backend(backend: str, device: torch.device, precision: str) -> None:
    """Raise a one-line error when ``backend`` cannot run on ``device`` at ``precision``."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend {backend}: choose from {', '.join(BACKENDS)}")
    if backend == "torch":
        return
    if device.type != "cpu":
        raise ValueError(f"--backend {backend} runs on the CPU: pass --device cpu")
    allowed = ("fp32",) if backend == "onnxruntime" else ("fp32", "bf16")
    if precision not in allowed:
        raise ValueError(
            f"--backend {backend} runs {' or '.join(allowed)}, not --precision {precision}"
        )


class GraphRunner:
    """One export wrapper as a graph: ``runner(*tensors) -> Tensor`` (float32, CPU).

    Args:
        wrapper: a :class:`~geomprompt.export.onnx.PromptOnnxModel` or ``SegmentOnnxModel``.
        backend: ``onnxruntime`` or ``openvino``.
        precision: ``fp32`` (both) or ``bf16`` (OpenVINO on a CPU with bf16).
        graph: a prebuilt ``.onnx`` / ``.xml`` file to run instead of exporting ``wrapper``.
        threads: inference threads (None: the runtime's choice).
        example_hw: tracing size of the export (the graph keeps B, H and W dynamic).
    """

    def __init__(
        self,
        wrapper: nn.Module | None,
        backend: str,
        precision: str = "fp32",
        graph: str | os.PathLike | None = None,
        threads: int | None = None,
        example_hw: tuple[int, int] = (64, 64),
    ) -> None:
        from geomprompt.export.onnx import export_onnx, onnx_session

        if backend not in BACKENDS[1:]:
            raise ValueError(f"GraphRunner backend must be onnxruntime or openvino, got {backend}")
        self.backend, self.precision, self.threads = backend, precision, threads
        self._tmp: tempfile.TemporaryDirectory | None = None
        if graph is None:
            if wrapper is None:
                raise ValueError("GraphRunner needs a wrapper module or a graph file")
            self._tmp = tempfile.TemporaryDirectory(prefix="gp_graph_")
            graph = export_onnx(wrapper, Path(self._tmp.name) / "graph.onnx", example_hw)
        elif not Path(graph).is_file():
            raise FileNotFoundError(f"graph {graph} does not exist")
        self.graph = str(graph)
        self._compiled: dict[tuple, Any] = {}
        if backend == "onnxruntime":
            if Path(graph).suffix != ".onnx":
                raise ValueError(f"--backend onnxruntime runs .onnx graphs, got {graph}")
            self._session = onnx_session(graph, threads)
            self.input_names = [i.name for i in self._session.get_inputs()]
        else:
            from geomprompt.export.openvino import read_openvino

            self._model = read_openvino(graph)
            self.input_names = [i.get_any_name() for i in self._model.inputs]

    def __call__(self, *tensors: Tensor) -> Tensor:
        arrays = [t.detach().float().cpu().numpy() for t in tensors]
        if self.backend == "onnxruntime":
            out = self._session.run(None, dict(zip(self.input_names, arrays)))[0]
            return torch.from_numpy(np.asarray(out))
        key = tuple(a.shape for a in arrays)
        runner = self._compiled.get(key)
        if runner is None:  # static shapes compile to faster kernels; one per image size
            from geomprompt.export.openvino import OpenVinoRunner

            shape = {n: a.shape for n, a in zip(self.input_names, arrays)}
            runner = OpenVinoRunner(self._model, self.precision, self.threads, shape)
            self._compiled[key] = runner
        return torch.from_numpy(runner(*arrays))
