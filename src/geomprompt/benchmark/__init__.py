"""Efficiency benchmark of GeomPrompt against monocular depth estimators, and its fast paths.

* :func:`~geomprompt.benchmark.bench.run_bench`: parameters, fvcore-style MACs, latency and peak
  memory for every row in one run (``geomprompt bench``, flags from
  :class:`~geomprompt.benchmark.config.BenchConfig`); the rows are in :mod:`.rows`.
* :mod:`~geomprompt.benchmark.fast`: bf16 / fp16, channels-last, ``torch.compile``, onnxruntime
  and OpenVINO paths for the prompt module; :mod:`.compare` compares them with eager fp32 and
  keeps the ones that are faster and agree.
* :mod:`~geomprompt.benchmark.frame`: the whole frame (depth + segmenter) and
  :mod:`~geomprompt.benchmark.roofline`, what this CPU allows.
* :mod:`~geomprompt.benchmark.flops`: operation counting over PyTorch's dispatcher.

Names are imported lazily so that ``geomprompt --help`` does not import torch.
"""

from geomprompt.lazy import lazy_attributes

#: The rows of the efficiency table, in order (``geomprompt bench --models``).
DEFAULT_MODELS: tuple[str, ...] = (
    "geomprompt",
    "geomprompt_fastest",
    "geomprompt_recovery",
    "da2_vits",
    "da2_vitb",
    "da2_vitb_plain_attn",
    "metric3d_vits",
    "dformer_base",
    "geminifusion_mit_b3",
    "dformerv2_base",
)

_WHERE = {
    "BenchConfig": "config",
    "input_sizes": "rows",
    "markdown_table": "report",
    "run_bench": "bench",
    "FAST_PATHS": "fast",
    "build_fast_path": "fast",
    "list_fast_paths": "fast",
    "KEEP_MIN_AGREEMENT": "compare",
    "count_ops": "flops",
    "peak_memory": "flops",
}
__all__ = sorted([*_WHERE, "DEFAULT_MODELS"])

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)
