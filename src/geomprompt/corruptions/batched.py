"""The depth-corruption suite, batched torch path (vectorised, runs on any device).

Reimplements the seven depth corruptions of "GeomPrompt" (paper, sections 4.1 and 4.4) as
released in the authors' repository kja7/geomprompt (MIT licence); see docs/corruptions.md.

Same definitions as :mod:`geomprompt.corruptions.exact` (its parameter formulas, written on
float64 tensors so that rounding matches Python's), vectorised over the batch: one pass per
corruption kind present in the batch, never a loop over pixels, rectangles or bands. Each image may
get its own corruption and severity.

Agreement with the exact path:

* ``quantize``: identical (same float32 operations, true division on every device).
* ``blur``: the window sums come from a float64 integral image, so the result is the exact box
  mean rounded to float32. The exact path accumulates its integral image in float32 like the
  original; that is exact while every prefix sum stays below 2**24 (about 250x250 pixels), so both
  paths agree bit for bit there. On larger maps the original's float32 sums drift, by up to 2 LSB
  on a few percent of pixels at 480x640 (measured
  on uniform-noise maps).
* random corruptions: the same distributions, drawn from a ``torch.Generator`` (not numpy's
  stream), so they agree in distribution, not bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from geomprompt.corruptions.exact import CORRUPTIONS, check_name, check_severity

__all__ = ["corrupt_batch"]

_MAX_HOLES = 20  # hole_count(1.0)
_MAX_BANDS = 24  # band_count(1.0)
_MAX_RADIUS = 4  # blur_kernel(1.0) // 2


def _unit(shape: tuple[int, ...], device: torch.device, gen: torch.Generator | None) -> Tensor:
    """``U[0,1)`` samples, float64."""
    return torch.rand(shape, generator=gen, device=device, dtype=torch.float64)


def _uniform(
    shape: tuple[int, ...], low: Tensor, high: Tensor, gen: torch.Generator | None
) -> Tensor:
    """``low + (high - low) * U[0,1)`` with ``low``, ``high`` ``(n,)`` float64 -> ``(n, ...)``."""
    u = _unit(shape, low.device, gen)
    view = (-1,) + (1,) * (len(shape) - 1)
    return low.view(view) + (high - low).view(view) * u


def _as_image(v: Tensor) -> Tensor:
    """Per-image scalars ``(n,)`` float64 -> float32 ``(n,1,1,1)``."""
    return v.to(torch.float32).view(-1, 1, 1, 1)


def _quantize(x: Tensor, s: Tensor, gen: torch.Generator | None) -> Tensor:
    levels = _as_image(torch.clamp(torch.round(64 - 60 * s), min=2) - 1)
    c255 = torch.full((), 255.0, device=x.device)  # a tensor divisor: true division everywhere
    return torch.round(x / c255 * levels) / levels * c255


def _hole(x: Tensor, s: Tensor, gen: torch.Generator | None) -> Tensor:
    n, _, h, w = x.shape
    count = torch.clamp(torch.round(2 + 18 * s), min=1)  # (n,)
    extent = 0.06 + 0.22 * s

    def side(size: int) -> Tensor:
        lo = torch.full_like(s, float(max(4, int(0.02 * size))))
        hi = torch.clamp(torch.floor(extent * size), min=5)
        return torch.floor(_uniform((n, _MAX_HOLES), lo, hi, gen))  # integers in [lo, hi)

    rect_h, rect_w = side(h), side(w)
    top = torch.floor(_unit(rect_h.shape, x.device, gen) * (h - rect_h + 1).clamp(min=1))
    left = torch.floor(_unit(rect_w.shape, x.device, gen) * (w - rect_w + 1).clamp(min=1))
    used = torch.arange(_MAX_HOLES, device=x.device, dtype=torch.float64) < count[:, None]
    ys = torch.arange(h, device=x.device, dtype=torch.float64)
    xs = torch.arange(w, device=x.device, dtype=torch.float64)
    rows = (ys >= top[..., None]) & (ys < (top + rect_h)[..., None]) & used[..., None]  # (n,R,H)
    cols = (xs >= left[..., None]) & (xs < (left + rect_w)[..., None])  # (n,R,W)
    covered = torch.bmm(rows.transpose(1, 2).to(x.dtype), cols.to(x.dtype)) > 0  # (n,H,W)
    return x.masked_fill(covered[:, None], 0.0)


def _dropout(x: Tensor, s: Tensor, gen: torch.Generator | None) -> Tensor:
    p = (0.01 + 0.39 * s).view(-1, 1, 1, 1)
    return x.masked_fill(_unit(x.shape, x.device, gen) < p, 0.0)


def _noise(x: Tensor, s: Tensor, gen: torch.Generator | None) -> Tensor:
    z = torch.randn(x.shape, generator=gen, device=x.device, dtype=torch.float64)
    return x + (z * (2.0 + 34.0 * s).view(-1, 1, 1, 1)).to(x.dtype)


def _blur(x: Tensor, s: Tensor, gen: torch.Generator | None) -> Tensor:
    n, _, h, w = x.shape
    k = torch.clamp(torch.round(1 + 8 * s), min=1)
    k = torch.where(k % 2 == 0, k + 1, k).to(torch.long)  # (n,) odd sizes 1..9
    r = k // 2
    p = _MAX_RADIUS
    # Edge padding by the largest radius serves every kernel: replicated values are the same.
    padded = F.pad(x, (p, p, p, p), mode="replicate").to(torch.float64)[:, 0]
    integral = F.pad(padded.cumsum(1).cumsum(2), (1, 0, 1, 0))  # (n, H+2p+1, W+2p+1)
    ys = torch.arange(h, device=x.device)[None] + p  # (1,H) centre rows in padded coordinates
    xs = torch.arange(w, device=x.device)[None] + p
    y_lo, y_hi = (ys - r[:, None])[:, :, None], (ys + r[:, None] + 1)[:, :, None]  # (n,H,1)
    x_lo, x_hi = (xs - r[:, None])[:, None, :], (xs + r[:, None] + 1)[:, None, :]  # (n,1,W)
    b = torch.arange(n, device=x.device)[:, None, None]
    window = (
        integral[b, y_hi, x_hi]
        - integral[b, y_lo, x_hi]
        - integral[b, y_hi, x_lo]
        + integral[b, y_lo, x_lo]
    )
    return window.to(x.dtype)[:, None] / _as_image((k * k).to(torch.float64))


def _banding(x: Tensor, s: Tensor, gen: torch.Generator | None) -> Tensor:
    n, _, h, _ = x.shape
    count = torch.clamp(torch.round(4 + 20 * s), min=2).to(torch.long)  # (n,)
    band_h = torch.clamp(h // count, min=1)
    rows = torch.arange(h, device=x.device)[None]
    band = torch.minimum(rows // band_h[:, None], count[:, None] - 1)  # (n,H) band of each row
    offset = _uniform((n, _MAX_BANDS), -25.0 * s, 25.0 * s, gen).to(x.dtype)
    scale = _uniform((n, _MAX_BANDS), 1.0 - 0.2 * s, 1.0 + 0.2 * s, gen).to(x.dtype)
    row_offset = torch.gather(offset, 1, band)[:, None, :, None]  # (n,1,H,1)
    row_scale = torch.gather(scale, 1, band)[:, None, :, None]
    return x * row_scale + row_offset


def _scale_shift(x: Tensor, s: Tensor, gen: torch.Generator | None) -> Tensor:
    scale = _uniform((x.shape[0],), 1.0 - 0.35 * s, 1.0 + 0.35 * s, gen)
    shift = _uniform((x.shape[0],), -50.0 * s, 50.0 * s, gen)
    return x * _as_image(scale) + _as_image(shift)


_KINDS: dict[str, Callable[[Tensor, Tensor, torch.Generator | None], Tensor]] = {
    "quantize": _quantize,
    "hole": _hole,
    "dropout": _dropout,
    "noise": _noise,
    "blur": _blur,
    "banding": _banding,
    "scale_shift": _scale_shift,
}


def _check_depth(depth: Tensor) -> None:
    if not isinstance(depth, Tensor):
        raise ValueError(f"depth must be a torch.Tensor (B,1,H,W), got {type(depth).__name__}")
    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(
            f"depth must be (B,1,H,W), got shape {tuple(depth.shape)}; "
            "take one channel (depth[:, :1]) and add a batch dimension if needed"
        )
    if depth.numel() == 0:
        raise ValueError(f"depth is empty (shape {tuple(depth.shape)})")
    if depth.dtype != torch.uint8 and not depth.is_floating_point():
        raise ValueError(f"depth must be uint8 or float on the 0..255 scale, got {depth.dtype}")
    if depth.is_floating_point() and torch.isnan(depth).any():
        raise ValueError("depth carries NaN values; fill them (e.g. with 0 = missing) first")


def _names(names: Sequence[str | None] | str | None, batch: int) -> list[str | None]:
    if names is None or isinstance(names, str):
        names = [names] * batch
    names = list(names)
    if len(names) != batch:
        raise ValueError(f"got {len(names)} corruption names for a batch of {batch}")
    for name in names:
        if name is not None:
            check_name(name)
    return names


def _severities(severities: Tensor | Sequence[float] | float, batch: int, device) -> Tensor:
    s = torch.as_tensor(severities, dtype=torch.float64).to(device).reshape(-1)
    if s.numel() == 1:
        s = s.expand(batch)
    if s.numel() != batch:
        raise ValueError(f"got {s.numel()} severities for a batch of {batch}")
    if torch.isnan(s).any():
        raise ValueError("a severity is NaN; pass numbers in [0, 1]")
    if s.numel() and not bool(((s >= 0) & (s <= 1)).all()):
        check_severity(float(s[(s < 0) | (s > 1)][0]))  # the one rule of corrupt()
    return s


def corrupt_batch(
    depth: Tensor,
    names: Sequence[str | None] | str | None,
    severities: Tensor | Sequence[float] | float,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Corrupt a batch of 8-bit depth maps, each with its own corruption and severity.

    Args:
        depth: ``(B,1,H,W)``, uint8 or float holding 0..255 values, on any device.
        names: one name per image (``None`` leaves that image unchanged), or one name for all.
        severities: ``(B,)`` or a scalar; values outside [0, 1] are clamped.
        generator: a ``torch.Generator`` on ``depth``'s device, or ``None`` for the global RNG.

    Returns:
        ``(B,1,H,W)`` with ``depth``'s dtype and device. Corrupted images are clipped to
        [0, 255] and truncated to whole levels (as the exact path's uint8 cast); images named
        ``None`` are returned as they came.
    """
    _check_depth(depth)
    batch = depth.shape[0]
    per_image = _names(names, batch)
    s = _severities(severities, batch, depth.device)
    x = depth.to(torch.float32)
    out = x.clone()
    for kind in CORRUPTIONS:
        chosen = [i for i, name in enumerate(per_image) if name == kind]
        if not chosen:
            continue
        index = torch.tensor(chosen, device=depth.device)
        y = _KINDS[kind](x[index], s[index], generator)
        out[index] = torch.floor(y.clamp(0.0, 255.0))
    return out.to(depth.dtype)
