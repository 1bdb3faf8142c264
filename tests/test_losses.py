"""Losses: OHEM cross-entropy (as the authors), TV, L1 of delta and their combination."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from geomprompt.training.losses import (
    delta_l1_loss,
    keep_loss,
    ohem_cross_entropy,
    prompt_loss,
    tv_loss,
)


def _binary_logits(p: np.ndarray, labels: np.ndarray) -> torch.Tensor:
    """Two-class logits (1,2,H,W) whose softmax gives probability ``p`` to ``labels``."""
    t = np.log(p) - np.log1p(-p)  # logit: softmax([0, t])[1] = p
    sign = np.where(labels == 1, 1.0, -1.0)
    logits = np.stack([np.zeros_like(t), sign * t])  # class 0 gets p when the label is 0
    return torch.tensor(logits[None], dtype=torch.float32)


def test_ohem_tiny_hand_example_below_min_kept():
    # 3 valid pixels (< 256): no mining, every valid pixel counts, even the easy p = 0.9 one.
    logits = torch.tensor(
        [[[[0.0, 0.0, 0.0, 5.0]], [[math.log(9.0), 0.0, -math.log(3.0), -5.0]]]]
    )  # (1,2,1,4): p(class 1) = 0.9, 0.5, 0.25; last pixel ignored
    labels = torch.tensor([[[1, 1, 1, 255]]])
    expected = -(math.log(0.9) + math.log(0.5) + math.log(0.25)) / 3
    assert ohem_cross_entropy(logits, labels).item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize(
    "p_range, kth_above_threshold", [((0.05, 0.99), True), ((0.01, 0.7), False)]
)
def test_ohem_against_numpy_reference(p_range, kth_above_threshold):
    rng = np.random.default_rng(0)
    h, w = 20, 20
    labels = rng.integers(0, 2, (h, w))
    ignored = np.zeros(h * w, bool)
    ignored[rng.choice(h * w, 50, replace=False)] = True
    ignored = ignored.reshape(h, w)
    p_valid = np.linspace(*p_range, int((~ignored).sum()))
    rng.shuffle(p_valid)
    p = np.full((h, w), 1e-4)  # ignored pixels are very hard: they must not count
    p[~ignored] = p_valid
    logits = _binary_logits(p, labels)
    target = torch.tensor(np.where(ignored, 255, labels)[None])

    # The authors' rule, on the float64 probabilities.
    kth = np.sort(p_valid)[255]
    assert (kth > 0.6) == kth_above_threshold
    threshold = max(0.6, kth)
    assert np.min(np.abs(p_valid - threshold)[p_valid != threshold]) > 1e-4  # no near-ties
    kept = p_valid[p_valid <= threshold]
    expected = -np.log(kept).mean()
    if kth_above_threshold:
        assert kept.size == 256
    else:
        assert 256 < kept.size < p_valid.size

    got = ohem_cross_entropy(logits, target)
    assert got.item() == pytest.approx(expected, rel=1e-5)


def test_ohem_is_global_over_the_batch():
    # Image 0 easy (p = 0.95), image 1 hard (p = 0.3), 200 pixels each: the 256th smallest p over
    # the batch is 0.95, so everything is kept (per-image mining would drop image 0).
    labels = np.ones((10, 20), int)
    easy, hard = (
        _binary_logits(np.full((10, 20), 0.95), labels),
        _binary_logits(np.full((10, 20), 0.3), labels),
    )
    logits = torch.cat([easy, hard])
    target = torch.ones(2, 10, 20, dtype=torch.long)
    expected = -(math.log(0.95) + math.log(0.3)) / 2
    assert ohem_cross_entropy(logits, target).item() == pytest.approx(expected, rel=1e-5)


def test_ohem_ignored_pixels_have_no_effect_and_no_gradient():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5, 24, 24, generator=g, requires_grad=True)
    labels = torch.randint(0, 5, (2, 24, 24), generator=g)
    labels[:, :6] = 255
    loss = ohem_cross_entropy(logits, labels)
    loss.backward()
    assert logits.grad is not None
    assert logits.grad[:, :, :6].abs().max() == 0
    assert logits.grad[:, :, 6:].abs().max() > 0
    changed = logits.detach().clone()
    changed[:, :, :6] = 100 * torch.randn(2, 5, 6, 24, generator=g)
    assert ohem_cross_entropy(changed, labels).item() == pytest.approx(loss.item(), rel=1e-6)


def test_ohem_all_ignored_is_zero_and_differentiable():
    logits = torch.randn(1, 3, 4, 4, requires_grad=True)
    labels = torch.full((1, 4, 4), 255)
    loss = ohem_cross_entropy(logits, labels)
    assert loss.item() == 0.0
    loss.backward()
    assert logits.grad is not None and logits.grad.abs().max() == 0


def test_ohem_rejects_bad_inputs():
    logits = torch.randn(1, 3, 4, 4)
    with pytest.raises(ValueError, match="upsample the logits"):
        ohem_cross_entropy(logits, torch.zeros(1, 8, 8, dtype=torch.long))
    with pytest.raises(ValueError, match=r"\[0, 2\]"):
        ohem_cross_entropy(logits, torch.full((1, 4, 4), 3))
    with pytest.raises(ValueError, match="integer"):
        ohem_cross_entropy(logits, torch.zeros(1, 4, 4))


def test_tv_and_l1_by_hand():
    raw = torch.tensor([[[[0.0, 1.0, 3.0], [2.0, 2.0, 2.0]]]])
    # dy: |2-0|, |2-1|, |2-3| -> 4/3; dx: |1-0|, |3-1|, 0, 0 -> 3/4
    assert tv_loss(raw).item() == pytest.approx(4 / 3 + 3 / 4)
    delta = torch.tensor([[[[-1.0, 2.0], [0.5, -0.5]]]])
    assert delta_l1_loss(delta).item() == pytest.approx(1.0)


def test_prompt_loss_combines_terms_with_given_weights():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 4, 32, 32, generator=g)
    labels = torch.randint(0, 4, (2, 32, 32), generator=g)
    raw = 255 * torch.rand(2, 3, 32, 32, generator=g)
    delta = torch.randn(2, 1, 4, 4, generator=g)
    total, parts = prompt_loss(logits, labels, raw, delta)
    assert set(parts) == {"seg", "tv", "l1"}
    assert parts["seg"].item() == pytest.approx(ohem_cross_entropy(logits, labels).item())
    expected = parts["seg"] + 1e-5 * tv_loss(raw) + 5e-4 * delta_l1_loss(delta)
    assert total.item() == pytest.approx(expected.item(), rel=1e-6)
    total2, _ = prompt_loss(logits, labels, raw, delta, tv_weight=0.5, l1_weight=2.0)
    expected2 = parts["seg"] + 0.5 * parts["tv"] + 2.0 * parts["l1"]
    assert total2.item() == pytest.approx(expected2.item(), rel=1e-6)
    plain, parts_plain = prompt_loss(logits, labels, raw, delta, ohem=False)
    assert parts_plain["seg"].item() == pytest.approx(F.cross_entropy(logits, labels).item())
    # OHEM keeps the hard pixels only, so its mean CE is larger than the plain mean.
    assert parts["seg"].item() > parts_plain["seg"].item()


def test_keep_loss_counts_only_the_clean_images_by_hand():
    depth = torch.full((2, 1, 2, 2), 100.0)
    raw = depth.expand(-1, 3, -1, -1).clone()
    raw[0] += 51.0  # clean image moved by 51 grey levels everywhere
    raw[1] -= 255.0  # corrupted image: its correction is Recovery's job, not counted
    clean = torch.tensor([True, False])
    assert keep_loss(raw, depth, clean).item() == pytest.approx(51.0 / 255.0 / 2)
    assert keep_loss(depth.expand(-1, 3, -1, -1), depth, clean).item() == 0.0
    assert keep_loss(raw, depth, torch.tensor([False, False])).item() == 0.0
    with pytest.raises(ValueError, match="one size"):
        keep_loss(raw, depth[..., :1], clean)
