"""One exported graph in onnxruntime or OpenVINO: :class:`GraphRunner`.

Export's verification, bench's graph paths (the prompt's ``onnxruntime`` / ``openvino_*`` fast
paths, the segmenters and Depth Anything V2 of the whole-frame table) and
``Pipeline(..., backend="onnxruntime" | "openvino")`` all run their graphs through it:

* the source is a graph file (``.onnx``; ``.xml`` or ``.onnx`` for OpenVINO), an
  ``openvino.Model``, or an export wrapper (:class:`~geomprompt.export.onnx.PromptOnnxModel`,
  ``SegmentOnnxModel``) exported to a temporary ONNX file first;
* inputs are named (:attr:`GraphRunner.input_names`, e.g. ``rgb``, ``depth``, ``prompt``):
  :meth:`GraphRunner.run` takes ``{name: array}``, calling the runner takes tensors in that order;
* OpenVINO compiles one static-shape graph per input shape it sees (static graphs compile to
  faster kernels), at float32 or, on a CPU with bf16, bfloat16 inference precision;
* :meth:`GraphRunner.with_threads` gives the same graph at another thread count.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from geomprompt import runtime

__all__ = ["BACKENDS", "GRAPH_BACKENDS", "GraphRunner", "check_backend"]

#: ``--backend`` values of ``geomprompt predict``.
BACKENDS: tuple[str, ...] = ("torch", "onnxruntime", "openvino")
#: The backends that run a graph.
GRAPH_BACKENDS: tuple[str, ...] = ("onnxruntime", "openvino")
#: Inference precisions per graph backend (INT8 is a property of a graph, not a precision).
PRECISIONS: dict[str, tuple[str, ...]] = {"onnxruntime": ("fp32",), "openvino": ("fp32", "bf16")}
_OPENVINO_HINTS = {"fp32": "f32", "bf16": "bf16"}


def check_backend(backend: str, device: torch.device, precision: str) -> None:
    """Raise a one-line error when ``backend`` cannot run on ``device`` at ``precision``."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend {backend}: choose from {', '.join(BACKENDS)}")
    if backend == "torch":
        return
    if device.type != "cpu":
        raise ValueError(f"--backend {backend} runs on the CPU: pass --device cpu")
    allowed = PRECISIONS[backend]
    if precision not in allowed:
        raise ValueError(
            f"--backend {backend} runs {' or '.join(allowed)}, not --precision {precision}"
        )


def _check_precision(backend: str, precision: str) -> None:
    if precision not in PRECISIONS[backend]:
        if backend == "openvino":
            raise ValueError(
                f"OpenVINO precision {precision!r}: choose fp32 or bf16 (INT8 is a graph: "
                "geomprompt export --format openvino --quantize int8)"
            )
        raise ValueError(f"onnxruntime runs fp32 graphs, not {precision!r}")
    if precision == "bf16" and not runtime.cpu_has_bf16():
        raise ValueError(
            "--precision bf16 with the OpenVINO backend needs a CPU with bf16 support "
            "(AMX or avx512_bf16); this one has none: use --precision fp32"
        )


class GraphRunner:
    """An exported graph on the CPU: ``runner.run({name: array}) -> first output`` (float32).

    Args:
        source: a graph file, an ``openvino.Model`` (OpenVINO only) or an export wrapper module
            (exported to a temporary ONNX file traced at ``example_hw``; B, H and W stay dynamic).
        backend: ``onnxruntime`` or ``openvino``.
        precision: ``fp32`` (both) or ``bf16`` (OpenVINO on a CPU with bf16).
        threads: inference threads (None: the runtime's choice, all cores).
        shapes: OpenVINO: compile for these static input shapes now, e.g.
            ``{"rgb": (1, 3, 480, 640)}`` (a graph whose shapes are all static is compiled for
            them now; other shapes compile at their first call).
        example_hw: tracing size when ``source`` is a module.
    """

    def __init__(
        self,
        source: str | os.PathLike | nn.Module | Any,
        backend: str,
        precision: str = "fp32",
        threads: int | None = None,
        shapes: Mapping[str, Sequence[int]] | None = None,
        example_hw: tuple[int, int] = (64, 64),
    ) -> None:
        if backend not in GRAPH_BACKENDS:
            raise ValueError(f"GraphRunner backend must be onnxruntime or openvino, got {backend}")
        _check_precision(backend, precision)
        self.backend, self.precision, self.threads = backend, precision, threads
        self._tmp: tempfile.TemporaryDirectory | None = None
        if isinstance(source, nn.Module):
            from geomprompt.export.onnx import export_onnx

            self._tmp = tempfile.TemporaryDirectory(prefix="gp_graph_")
            source = export_onnx(source, Path(self._tmp.name) / "graph.onnx", example_hw)
        self.graph: str | None = None
        self._compiled: dict[tuple[tuple[int, ...], ...], Any] = {}
        if isinstance(source, (str, os.PathLike)):
            if not Path(source).is_file():
                raise FileNotFoundError(f"graph {source} does not exist")
            self.graph = str(source)
        if backend == "onnxruntime":
            self._open_onnxruntime()
        else:
            self._model = self._read_openvino(source)
            ports = self._model.inputs
            self.input_names = [p.get_any_name() if p.get_names() else f"input{k}"
                                for k, p in enumerate(ports)]  # fmt: skip
            if shapes:
                self._openvino_request(tuple(tuple(shapes[n]) for n in self.input_names))
            elif all(p.get_partial_shape().is_static for p in ports):  # compiled once, now
                self._openvino_request(tuple(tuple(p.get_shape()) for p in ports))

    # ------------------------------------------------------------------------ construction
    def _open_onnxruntime(self) -> None:
        from geomprompt.export.onnx import onnx_session

        if self.graph is None or Path(self.graph).suffix != ".onnx":
            raise ValueError(f"--backend onnxruntime runs .onnx graphs, got {self.graph}")
        self._session = onnx_session(self.graph, self.threads)
        self.input_names = [i.name for i in self._session.get_inputs()]

    def _read_openvino(self, source: Any) -> Any:
        from geomprompt.export.openvino import read_openvino

        return read_openvino(source) if self.graph is not None else source

    def with_threads(self, threads: int | None) -> GraphRunner:
        """The same graph (not read or exported again) at ``threads`` inference threads; the
        static shapes compiled so far are compiled again for the new count."""
        other = object.__new__(GraphRunner)
        other.backend, other.precision, other.threads = self.backend, self.precision, threads
        other.graph, other._tmp, other._compiled = self.graph, self._tmp, {}
        if self.backend == "onnxruntime":
            other._open_onnxruntime()
        else:
            other._model, other.input_names = self._model, self.input_names
            for key in self._compiled:
                other._openvino_request(key)
        return other

    def _openvino_request(self, key: tuple[tuple[int, ...], ...]) -> Any:
        """The infer request of the graph compiled for the input shapes ``key``."""
        request = self._compiled.get(key)
        if request is None:
            from geomprompt.export.openvino import _ov

            model = self._model.clone()
            model.reshape({port: list(s) for port, s in zip(model.inputs, key)})
            config: dict[str, Any] = {
                "INFERENCE_PRECISION_HINT": _OPENVINO_HINTS[self.precision],
                "PERFORMANCE_HINT": "LATENCY",
            }
            if self.threads is not None:
                config["INFERENCE_NUM_THREADS"] = int(self.threads)
            compiled = _ov().Core().compile_model(model, "CPU", config)
            request = compiled.create_infer_request()
            self._compiled[key] = request
        return request

    # ------------------------------------------------------------------------------- calls
    def run(self, inputs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The graph's first output for ``{input name: array}`` (float32, every input given)."""
        missing = [n for n in self.input_names if n not in inputs]
        if missing or len(inputs) != len(self.input_names):
            raise ValueError(
                f"the graph takes the inputs {', '.join(self.input_names)}, got "
                f"{', '.join(inputs) or 'none'}"
            )
        arrays = [np.ascontiguousarray(inputs[n], dtype=np.float32) for n in self.input_names]
        if self.backend == "onnxruntime":
            out = self._session.run(None, dict(zip(self.input_names, arrays)))[0]
            return np.asarray(out)
        request = self._openvino_request(tuple(a.shape for a in arrays))
        return np.array(request.infer(dict(enumerate(arrays)))[0], copy=True)

    def __call__(self, *tensors: Tensor) -> Tensor:
        """``runner(*tensors) -> Tensor``: the inputs in :attr:`input_names` order (any device
        and float dtype; run as float32 on the CPU), the first output as a CPU float32 tensor."""
        if len(tensors) != len(self.input_names):
            raise ValueError(
                f"the graph takes {len(self.input_names)} inputs ({', '.join(self.input_names)}), "
                f"got {len(tensors)}"
            )
        arrays = [t.detach().float().cpu().numpy() for t in tensors]
        return torch.from_numpy(self.run(dict(zip(self.input_names, arrays))))
