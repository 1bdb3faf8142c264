"""GeomPrompt: keep a frozen RGB-D semantic segmenter working when its depth sensor fails.

    import geomprompt as gp

    pipe = gp.Pipeline.from_checkpoints(segmenter_checkpoint="runs/seg", prompt_checkpoint="runs/gp")
    result = pipe(rgb)                  # (H,W,3) uint8 -> result.labels (H,W)
    broken = gp.corrupt(depth, "hole", 0.8, seed=0)

Every name below is imported on first use, so ``import geomprompt`` stays light (no torch) and
has no side effects (no CUDA, network or global state).

* models: :func:`create_model`, :func:`list_models`, :func:`load_segmenter`, :func:`load_prompt`
  (and the types they return: :class:`FrozenSegmenter`, :class:`PromptCheckpoint`,
  :class:`PromptOutput`);
* inference: :class:`Pipeline` (one call per frame, ``route="auto"``; ``run_recording`` for a
  robot recording), :class:`PipelineResult`, :func:`read_image`, :func:`read_depth` (the segmenter's depth),
  :func:`read_depth_m` (metres; ``depth_format="tum"``, ``"sunrgbd-raw"``, ``"nyu-raw"``, ...);
* robot recordings: :class:`RecordingReader` (paired colour + metric depth frames of a
  ``.bag`` / ``.mcap`` / ROS 2 bag, :class:`RecordingOptions`), :func:`encode_depth` (metric
  depth -> the segmenter's 8-bit depth);
* depth corruptions: :func:`corrupt`, :func:`list_corruptions`;
* data and training: :func:`synth`, :func:`train_segmenter`, :func:`train_prompt`;
* evaluation: :func:`evaluate`.
"""

from geomprompt.lazy import lazy_attributes

__version__ = "0.1.0"

__all__ = [
    "FrozenSegmenter",
    "Pipeline",
    "PipelineResult",
    "PromptCheckpoint",
    "PromptOutput",
    "RecordingOptions",
    "RecordingReader",
    "corrupt",
    "create_model",
    "encode_depth",
    "evaluate",
    "list_corruptions",
    "list_models",
    "load_prompt",
    "load_segmenter",
    "read_depth",
    "read_depth_m",
    "read_image",
    "synth",
    "train_prompt",
    "train_segmenter",
]

_WHERE = {
    "create_model": "models.registry",
    "list_models": "models.registry",
    "load_segmenter": "api",
    "load_prompt": "models.io",
    "FrozenSegmenter": "models.segmenter",
    "PromptCheckpoint": "models.io",
    "PromptOutput": "models.geomprompt",
    "Pipeline": "predict",
    "PipelineResult": "predict",
    "read_image": "predict.io",
    "read_depth": "predict.io",
    "read_depth_m": "predict.io",
    "RecordingReader": "recordings.reader",
    "RecordingOptions": "recordings.reader",
    "encode_depth": "depth_encoding",
    "corrupt": "corruptions",
    "list_corruptions": "corruptions",
    "synth": "api",
    "train_segmenter": "api",
    "train_prompt": "api",
    "evaluate": "evaluation.evaluate",
}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, [*__all__, "__version__"])
