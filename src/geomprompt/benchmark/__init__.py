"""Efficiency benchmark of GeomPrompt against monocular depth estimators, and its fast paths.

* :func:`~geomprompt.benchmark.bench.run_bench`: parameters, fvcore-style MACs, latency and peak
  memory for every model in one run (``geomprompt bench``).
* :mod:`~geomprompt.benchmark.fast`: bf16 / fp16, channels-last, ``torch.compile`` and
  onnxruntime paths for the prompt module.
* :mod:`~geomprompt.benchmark.flops`: operation counting over PyTorch's dispatcher.
"""

from geomprompt.benchmark.bench import DEFAULT_MODELS, input_sizes, markdown_table, run_bench
from geomprompt.benchmark.fast import FAST_PATHS, build_fast_path, list_fast_paths
from geomprompt.benchmark.flops import count_ops, peak_memory

__all__ = [
    "DEFAULT_MODELS",
    "FAST_PATHS",
    "build_fast_path",
    "count_ops",
    "input_sizes",
    "list_fast_paths",
    "markdown_table",
    "peak_memory",
    "run_bench",
]
