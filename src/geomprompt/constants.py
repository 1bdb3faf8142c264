"""The one place for normalisation constants and value conventions.

Conventions used across the package:

* RGB tensors handed to any public API are ImageNet-normalised, in RGB channel order.
* Depth handed to any public API is on the 8-bit scale: 0..255, near = 0, ``(B,1,H,W)`` or
  ``(B,3,H,W)``.
* A *normalised prompt* is in DFormer's depth space: ``(d/255 - 0.48) / 0.28`` with 3 channels.
"""

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

#: DFormer's depth statistics, used by the prompt modules for every segmenter (the paper).
DEPTH_MEAN: float = 0.48
DEPTH_STD: float = 0.28

#: Longest image side segmented: the app resizes larger uploads to it, the Pipeline refuses
#: them (docs/deployment.md).
MAX_SIDE: int = 4096
#: Pixels above which the Pipeline warns that an image is large (its time and memory).
LARGE_PIXELS: int = 1024 * 1024
#: Memory a forward pass holds per input pixel, for the warning on large images (measured for
#: dformer_base in fp32 on a CPU: 2.3 GB at 2048x2048).
BYTES_PER_PIXEL: int = 550

#: Label value that every loss and metric ignores.
IGNORE_INDEX: int = 255

#: The two prompt methods: their registered model, the flag that takes their checkpoint and
#: their name in messages.
PROMPT_METHODS: dict[str, str] = {
    "geomprompt": "geomprompt_vits16",
    "recovery": "geomprompt_recovery_vits16",
}
PROMPT_FLAGS: dict[str, str] = {
    "geomprompt": "--prompt-checkpoint",
    "recovery": "--recovery-checkpoint",
}
METHOD_LABELS: dict[str, str] = {"geomprompt": "GeomPrompt", "recovery": "GeomPrompt-Recovery"}

#: The evaluation protocols (``geomprompt.data.transforms.eval_views``; docs/protocols.md).
EVAL_PROTOCOLS: tuple[str, ...] = ("dformer", "authors", "geminifusion", "single")
