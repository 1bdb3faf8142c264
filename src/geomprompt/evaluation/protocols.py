"""The inference protocols under which the paper's numbers are measured (GeomPrompt paper,
sections 4.2-4.3; see docs/evaluation.md).

* ``dformer``: DFormer's official multi-scale + flip evaluation (VCIP-RGBD/DFormer,
  ``utils/val_mm.py::evaluate_msf``, MIT): for each scale ``s`` in {0.5, 0.75, 1, 1.25, 1.5}, resize
  image and depth to ``ceil(int(s*H)/32)*32 x ceil(int(s*W)/32)*32`` (bilinear,
  align_corners=True), run with and without a horizontal flip, resize the logits back to
  ``H x W`` (bilinear, align_corners=True) and sum the softmax of the 10 passes.
* ``authors``: the GeomPrompt authors' variant (kja7/geomprompt ``evaluate.py``, MIT): resize to
  ``int(s*H) x int(s*W)`` (align_corners=False), zero-pad bottom/right to multiples of 32 (depth
  padded with 0 in DFormer's *normalised* depth space, i.e. ``0.48*255`` on the 8-bit scale, as
  their code pads the normalised tensor), crop the logits back, resize to ``H x W``
  (align_corners=False).
* ``geminifusion``: GeminiFusion's single-scale evaluation (JiaDingCN/GeminiFusion, MIT): the data
  transform resizes image, depth and label (short side 480, sides up to /32); one pass, no flip;
  the 1/4-resolution logits are resized bicubically to the label size.
* ``single``: one pass at native size, padded to /32 with zeros and cropped back.

The model is passed as ``forward(rgb, depth) -> logits`` so that whatever produces the depth
input from the *resized* RGB (a GeomPrompt prompt) is recomputed for every scale and flip.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from geomprompt import runtime
from geomprompt.constants import DEPTH_MEAN
from geomprompt.data.transforms import pad_to_multiple

__all__ = [
    "DFORMER_SCALES",
    "PROTOCOLS",
    "Forward",
    "Protocol",
    "default_protocol",
    "make_protocol",
    "predict",
]

#: ``forward(rgb (B,3,h,w), depth (B,1,h,w) 0..255 or None) -> logits (B,K,h',w')``.
Forward = Callable[[Tensor, Tensor | None], Tensor]

DFORMER_SCALES: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5)
PROTOCOLS: tuple[str, ...] = ("dformer", "authors", "geminifusion", "single")
_MULTIPLE = 32


@dataclass(frozen=True)
class Protocol:
    """One evaluation protocol.

    Attributes:
        name: one of :data:`PROTOCOLS`.
        scales: test-time scales (multi-scale protocols).
        flip: also run each scale horizontally flipped.
        short_side: ``geminifusion`` only: the short side the data transform resizes to.
    """

    name: str
    scales: tuple[float, ...] = (1.0,)
    flip: bool = False
    short_side: int | None = None

    @property
    def num_passes(self) -> int:
        return len(self.scales) * (2 if self.flip else 1)

    def transform(self):
        """The :class:`~geomprompt.data.EvalTransform` that loads an image for this protocol
        (GeminiFusion's resizes the short side, 480 unless ``short_side`` says otherwise)."""
        from geomprompt.data import EvalTransform

        if self.name == "geminifusion":
            return EvalTransform("geminifusion", short_side=self.short_side or 480)
        return EvalTransform(self.name)

    def describe(self) -> dict[str, object]:
        out: dict[str, object] = {"scales": list(self.scales), "flip": self.flip}
        if self.short_side is not None:
            out["short_side"] = self.short_side
        return out


def default_protocol(family: str) -> str:
    """The paper's protocol for a segmenter family: DFormer -> ``dformer``, GeminiFusion ->
    ``geminifusion``. DFormerv2 -> ``dformer`` too: its official SUN RGB-D configs
    (``local_configs/SUNRGBD/DFormerv2_*.py``) evaluate with the same ``evaluate_msf`` at scales
    {0.5, ..., 1.5} with flip (its NYUv2 configs use scale 1 with flip: ``--scales 1``)."""
    if family in ("dformer", "dformerv2"):
        return "dformer"
    if family == "geminifusion":
        return "geminifusion"
    raise ValueError(f"no default protocol for segmenter family {family!r}")


def make_protocol(
    name: str,
    scales: Sequence[float] | None = None,
    flip: bool | None = None,
    short_side: int | None = None,
) -> Protocol:
    """A :class:`Protocol` by name, with optional overrides of its scales, flip and short side."""
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}")
    if name in ("dformer", "authors"):
        base = Protocol(name, DFORMER_SCALES, True)
    elif name == "geminifusion":
        base = Protocol(name, (1.0,), False, 480)
    else:
        base = Protocol(name)
    if scales is not None:
        scales = tuple(float(s) for s in scales)
        if not scales or any(not s > 0 for s in scales):
            raise ValueError(f"--scales must be positive numbers, got {list(scales)}")
        base = replace(base, scales=scales)
    if flip is not None:
        base = replace(base, flip=bool(flip))
    if short_side is not None:
        if name != "geminifusion":
            raise ValueError("--short-side applies to the geminifusion protocol only")
        if short_side < _MULTIPLE:
            raise ValueError(f"--short-side must be at least {_MULTIPLE}, got {short_side}")
        base = replace(base, short_side=int(short_side))
    return base


def _resize(x: Tensor | None, size: tuple[int, int], align_corners: bool) -> Tensor | None:
    if x is None or tuple(x.shape[-2:]) == size:
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=align_corners)


def _pad(x: Tensor | None, value: float) -> Tensor | None:
    return None if x is None else pad_to_multiple(x, _MULTIPLE, value)


def _to_input_size(logits: Tensor, size: tuple[int, int]) -> Tensor:
    """Logits at the model's own resolution -> the input size (bilinear, align_corners=False),
    as the segmenters themselves do."""
    return _resize(logits.float(), size, False)


def _run(forward: Forward, rgb: Tensor, depth: Tensor | None, precision: str) -> Tensor:
    with runtime.autocast(rgb.device, precision):
        return forward(rgb, depth).float()


def _one_pass(
    forward: Forward,
    protocol: Protocol,
    rgb: Tensor,
    depth: Tensor | None,
    scale: float,
    flip: bool,
    precision: str,
) -> Tensor:
    """Logits of one pass, at the original ``H x W``."""
    h, w = rgb.shape[-2:]
    name = protocol.name
    if name == "dformer":
        size = (
            int(math.ceil(int(scale * h) / _MULTIPLE)) * _MULTIPLE,
            int(math.ceil(int(scale * w) / _MULTIPLE)) * _MULTIPLE,
        )
        x, d = _resize(rgb, size, True), _resize(depth, size, True)
        if flip:
            x, d = x.flip(-1), (d.flip(-1) if d is not None else None)
        logits = _to_input_size(_run(forward, x, d, precision), size)
        if flip:
            logits = logits.flip(-1)
        return _resize(logits, (h, w), True)
    if name == "authors":
        size = (max(1, int(h * scale)), max(1, int(w * scale)))
        align, depth_pad = False, DEPTH_MEAN * 255.0
    else:  # single, geminifusion
        size = (max(1, round(h * scale)), max(1, round(w * scale)))
        align, depth_pad = False, 0.0
    x, d = _resize(rgb, size, align), _resize(depth, size, align)
    if flip:
        x, d = x.flip(-1), (d.flip(-1) if d is not None else None)
    xp, dp = _pad(x, 0.0), _pad(d, depth_pad)
    raw = _run(forward, xp, dp, precision)
    if name == "geminifusion":
        logits = F.interpolate(raw, size=xp.shape[-2:], mode="bicubic", align_corners=False)
    else:
        logits = _to_input_size(raw, tuple(xp.shape[-2:]))
    logits = logits[..., : size[0], : size[1]]
    if flip:
        logits = logits.flip(-1)
    return _resize(logits, (h, w), align)


@torch.no_grad()
def predict(
    forward: Forward,
    rgb: Tensor,
    depth: Tensor | None,
    protocol: Protocol | str,
    precision: str = "auto",
) -> Tensor:
    """Class scores of ``rgb`` under ``protocol``: the softmax summed over all passes.

    Args:
        forward: the model, ``forward(rgb, depth) -> logits`` at any resolution (see
            :data:`Forward`); called once per scale and flip.
        rgb: ``(B,3,H,W)`` ImageNet-normalised RGB at the label size (for ``geminifusion``,
            already resized by the data transform).
        depth: ``(B,1,H,W)`` on the 8-bit scale, or ``None`` when ``forward`` needs no depth.
        protocol: a :class:`Protocol` or its name (default settings).
        precision: ``auto`` (float16 autocast on CUDA, none on a CPU), ``fp32``, ``bf16`` or
            ``fp16`` (see :func:`geomprompt.runtime.autocast`).

    Returns:
        ``(B,K,H,W)`` float32 sum of per-pass softmax probabilities (argmax = prediction).
    """
    if isinstance(protocol, str):
        protocol = make_protocol(protocol)
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must be (B,3,H,W), got {tuple(rgb.shape)}")
    if depth is not None and (depth.ndim != 4 or depth.shape[-2:] != rgb.shape[-2:]):
        raise ValueError(
            f"depth {tuple(depth.shape)} must be (B,1,H,W) at the RGB size {tuple(rgb.shape[-2:])}"
        )
    if depth is not None:
        depth = depth.float()
    scores: Tensor | None = None
    for scale in protocol.scales:
        for flip in (False, True) if protocol.flip else (False,):
            probs = _one_pass(forward, protocol, rgb, depth, scale, flip, precision).softmax(1)
            scores = probs if scores is None else scores + probs
    assert scores is not None
    return scores
