"""Training losses of GeomPrompt: OHEM cross-entropy, TV of the raw prompt, L1 of the residual.

Reimplements the training objective of "GeomPrompt" (paper, section 3.4; weights from section
4.1) as released in the authors' repository kja7/geomprompt (MIT licence); docs/recipe.md:

    loss = ohem_ce(logits, labels) + 1e-5 * tv(raw) + 5e-4 * mean|delta|

OHEM, as the authors compute it over the whole batch at once: ``p`` is the softmax probability
of the true class at every valid (non-255) pixel. If at least ``min_kept`` (256) pixels are valid,
``threshold = max(0.6, 256th smallest p)`` and only pixels with ``p <= threshold`` are kept;
with fewer valid pixels there is no mining and every valid pixel is kept. The loss is the plain
mean cross-entropy over the kept pixels. With no valid pixel it is a zero that still belongs to the
graph (``logits.sum() * 0``). Pixel selection runs without gradient, in float32.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from geomprompt.constants import IGNORE_INDEX

__all__ = [
    "delta_l1_loss",
    "distill_loss",
    "keep_loss",
    "ohem_cross_entropy",
    "prompt_loss",
    "tv_loss",
]


def _check_logits_labels(logits: Tensor, labels: Tensor, ignore_index: int) -> None:
    if logits.ndim != 4 or labels.ndim != 3:
        raise ValueError(
            f"expected logits (B,K,H,W) and labels (B,H,W), got {tuple(logits.shape)} and "
            f"{tuple(labels.shape)}"
        )
    if logits.shape[0] != labels.shape[0] or logits.shape[-2:] != labels.shape[-2:]:
        raise ValueError(
            f"logits {tuple(logits.shape)} and labels {tuple(labels.shape)} differ in batch or "
            "size; upsample the logits to the label size first (bilinear, align_corners=False)"
        )
    if labels.dtype.is_floating_point or labels.dtype == torch.bool:
        raise ValueError(f"labels must be an integer tensor, got {labels.dtype}")
    valid = labels != ignore_index
    if valid.any():
        lo, hi = int(labels[valid].min()), int(labels[valid].max())
        if lo < 0 or hi >= logits.shape[1]:
            raise ValueError(
                f"labels must be in [0, {logits.shape[1] - 1}] or {ignore_index} (ignored), "
                f"found values in [{lo}, {hi}]; map dataset labels with `label - 1` (0 -> 255)"
            )


def ohem_cross_entropy(
    logits: Tensor,
    labels: Tensor,
    thresh: float = 0.6,
    min_kept: int = 256,
    ignore_index: int = IGNORE_INDEX,
) -> Tensor:
    """Online hard-example-mined cross-entropy, exactly as the authors' ``ohem_loss``.

    Args:
        logits: ``(B,K,H,W)`` class scores at the label resolution.
        labels: ``(B,H,W)`` integer labels in ``[0, K)``, ``ignore_index`` for ignored pixels.
        thresh: probability threshold (0.6); raised to the ``min_kept``-th smallest ``p``.
        min_kept: pixels guaranteed to be kept when at least that many are valid (256).
        ignore_index: label value that is never counted (255).

    Returns:
        A scalar tensor.
    """
    _check_logits_labels(logits, labels, ignore_index)
    valid = labels != ignore_index
    if not bool(valid.any()):
        return logits.sum() * 0.0
    with torch.no_grad():
        target = labels.masked_fill(~valid, 0).long()
        prob = logits.float().softmax(1).gather(1, target.unsqueeze(1)).squeeze(1)
        values = prob[valid]
        if values.numel() >= min_kept:
            kth = float(values.kthvalue(min_kept).values)
            valid = valid & (prob <= max(float(thresh), kth))
    kept = labels.long().masked_fill(~valid, ignore_index)
    return F.cross_entropy(logits, kept, ignore_index=ignore_index)


def tv_loss(raw: Tensor) -> Tensor:
    """Anisotropic total variation ``mean|dy| + mean|dx|``: ``(B,C,H,W) -> ()``."""
    if raw.ndim != 4:
        raise ValueError(f"tv_loss expects (B,C,H,W), got {tuple(raw.shape)}")
    dy = (raw[:, :, 1:, :] - raw[:, :, :-1, :]).abs().mean()
    dx = (raw[:, :, :, 1:] - raw[:, :, :, :-1]).abs().mean()
    return dy + dx


def delta_l1_loss(delta: Tensor) -> Tensor:
    """Magnitude regulariser ``mean|delta|``: ``(B,1,H/8,W/8) -> ()``."""
    return delta.abs().mean()


def prompt_loss(
    logits: Tensor,
    labels: Tensor,
    raw: Tensor,
    delta: Tensor,
    tv_weight: float = 1e-5,
    l1_weight: float = 5e-4,
    ohem: bool = True,
    thresh: float = 0.6,
    min_kept: int = 256,
    ignore_index: int = IGNORE_INDEX,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The paper's objective: ``seg + tv_weight * tv(raw) + l1_weight * mean|delta|``.

    Args:
        logits: ``(B,K,H,W)`` segmenter output at label resolution.
        labels: ``(B,H,W)`` labels (``ignore_index`` ignored).
        raw: ``(B,3,H,W)`` the 0..255 prompt from the prompt module.
        delta: ``(B,1,H/8,W/8)`` the decoder residual from the prompt module.
        tv_weight: weight of the TV term (1e-5; 0 for the "no regulariser" ablation).
        l1_weight: weight of the L1 term (5e-4; 0 for the "no regulariser" ablation).
        ohem: OHEM cross-entropy (the paper) or, if False, plain cross-entropy.
        thresh: OHEM probability threshold, see :func:`ohem_cross_entropy`.
        min_kept: OHEM minimum kept pixels, see :func:`ohem_cross_entropy`.
        ignore_index: label value that is never counted.

    Returns:
        ``(total, parts)``: the scalar to backpropagate and the unweighted terms
        ``{"seg": ..., "tv": ..., "l1": ...}``.
    """
    if ohem:
        seg = ohem_cross_entropy(logits, labels, thresh, min_kept, ignore_index)
    else:
        _check_logits_labels(logits, labels, ignore_index)
        if bool((labels != ignore_index).any()):
            seg = F.cross_entropy(logits, labels.long(), ignore_index=ignore_index)
        else:
            seg = logits.sum() * 0.0
    tv = tv_loss(raw)
    l1 = delta_l1_loss(delta)
    total = seg + tv_weight * tv + l1_weight * l1
    return total, {"seg": seg, "tv": tv, "l1": l1}


def keep_loss(raw: Tensor, depth_u8: Tensor, clean: Tensor) -> Tensor:
    """Recovery's correction on the images left clean: ``mean_b clean_b * mean|raw_b - d_b| / 255``.

    Args:
        raw: ``(B,3,H,W)`` Recovery's 0..255 prompt, ``clamp(d + s*tanh(U(delta)), 0, 255)``.
        depth_u8: ``(B,1,H,W)`` the depth it was given, on the 0..255 scale.
        clean: ``(B,)`` bool, True where that depth is the sensor's, uncorrupted.

    Returns:
        A scalar: zero when Recovery passes every clean depth through unchanged; averaged over
        the whole batch, so its weight does not depend on how many images are clean.
    """
    if raw.ndim != 4 or depth_u8.ndim != 4 or raw.shape[-2:] != depth_u8.shape[-2:]:
        raise ValueError(
            f"raw {tuple(raw.shape)} and depth {tuple(depth_u8.shape)} must be (B,C,H,W) "
            "of one size"
        )
    moved = (raw - depth_u8).abs().mean(dim=(1, 2, 3)) / 255.0
    return (moved * clean.to(moved.dtype)).mean()


def distill_loss(
    student: Tensor,
    teacher: Tensor,
    labels: Tensor,
    temperature: float = 1.0,
    ignore_index: int = IGNORE_INDEX,
) -> Tensor:
    """Distillation from the segmenter with real depth: ``T^2 * KL(teacher_T || student_T)``.

    ``p_T = softmax(logits / T)`` over the classes at every pixel;
    ``KL(q || p) = sum_k q_k (log q_k - log p_k)`` is computed per pixel and averaged over the
    valid pixels, those whose label is not ``ignore_index`` (the pixels the segmentation loss
    may count; the teacher's prediction plays no part in choosing them). ``T^2`` keeps the
    gradient's size independent of ``T`` (Hinton et al.). With no valid pixel it is a zero that
    still belongs to the graph. The teacher carries no gradient (it is detached here too).

    Args:
        student: ``(B,K,H,W)`` the segmenter's class scores with the prompt.
        teacher: ``(B,K,H,W)`` its class scores with the image's real depth.
        labels: ``(B,H,W)`` labels; only the pixels labelled ``ignore_index`` are left out.
        temperature: ``T > 0`` (1: the plain distributions).
        ignore_index: label value that is never counted (255).

    Returns:
        A scalar tensor.
    """
    _check_logits_labels(student, labels, ignore_index)
    if teacher.shape != student.shape:
        raise ValueError(
            f"teacher logits {tuple(teacher.shape)} and student logits "
            f"{tuple(student.shape)} must have one shape"
        )
    if not temperature > 0:
        raise ValueError(f"distillation temperature must be > 0, got {temperature}")
    valid = labels != ignore_index
    if not bool(valid.any()):
        return student.sum() * 0.0
    t = float(temperature)
    log_p = (student.float() / t).log_softmax(1)
    log_q = (teacher.detach().float() / t).log_softmax(1)
    kl = (log_q.exp() * (log_q - log_p)).sum(1)  # (B,H,W)
    return t * t * kl[valid].mean()
