"""The segmenter wrapper: input conventions, freezing, BN statistics that never move."""

import pytest
import torch

from geomprompt.constants import IMAGENET_MEAN, IMAGENET_STD
from geomprompt.models import create_model
from geomprompt.models.segmenter import FrozenSegmenter


def _rgb(b=1, h=64, w=64):
    return torch.randn(b, 3, h, w)


def test_dformer_gets_bgr_by_position_and_normalised_depth():
    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=5))
    unit = torch.rand(1, 3, 4, 4)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    rgb = (unit - mean) / std
    expected = (unit.flip(1) - mean) / std  # BGR, RGB-order stats by position
    torch.testing.assert_close(seg.rgb_input(rgb), expected)
    d = torch.full((1, 1, 4, 4), 255.0)
    torch.testing.assert_close(seg.depth_input_from_u8(d), torch.full((1, 3, 4, 4), 0.52 / 0.28))
    p = torch.randn(1, 3, 4, 4)
    assert torch.equal(seg.depth_input_from_prompt(p), p)


def test_geminifusion_conventions():
    seg = FrozenSegmenter(create_model("geminifusion_mit_b0", num_classes=5))
    rgb = _rgb(h=4, w=4)
    assert torch.equal(seg.rgb_input(rgb), rgb)
    d = torch.full((1, 1, 4, 4), 51.0)
    torch.testing.assert_close(seg.depth_input_from_u8(d), torch.full((1, 3, 4, 4), 0.2))
    # A prompt equal to the normalised depth gives the same input as the depth itself.
    p = (d.expand(-1, 3, -1, -1) / 255 - 0.48) / 0.28
    torch.testing.assert_close(seg.depth_input_from_prompt(p), seg.depth_input_from_u8(d))


@pytest.mark.parametrize("name", ["dformer_tiny", "geminifusion_mit_b0"])
def test_prompt_equal_to_depth_gives_same_logits(name):
    seg = FrozenSegmenter(create_model(name, num_classes=5))
    rgb = _rgb(h=64, w=96)
    d = torch.randint(0, 256, (1, 1, 64, 96)).float()
    p = (d.expand(-1, 3, -1, -1) / 255 - 0.48) / 0.28
    torch.manual_seed(3)
    a = seg(rgb, depth=d)
    torch.manual_seed(3)
    b = seg(rgb, prompt=p)
    assert a.shape == (1, 5, 64, 96)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_exactly_one_depth_input():
    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=5))
    with pytest.raises(ValueError, match="exactly one"):
        seg(_rgb())


def test_frozen_wrapper_gets_no_gradient_and_bn_stays():
    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=5))
    head = torch.nn.Conv2d(3, 3, 1)
    outer = torch.nn.ModuleDict({"seg": seg, "head": head})
    outer.train()
    assert not seg.model.training
    buffers = {k: v.clone() for k, v in seg.state_dict().items()}
    opt = torch.optim.SGD(head.parameters(), lr=0.1)
    rgb = _rgb(b=2)
    logits = seg(rgb, prompt=head(torch.randn(2, 3, 64, 64)))
    logits.mean().backward()
    opt.step()
    assert head.weight.grad is not None
    assert all(p.grad is None for p in seg.parameters())
    for k, v in seg.state_dict().items():
        assert torch.equal(v, buffers[k]), k


def test_unfrozen_wrapper_trains():
    seg = FrozenSegmenter(create_model("geminifusion_mit_b0", num_classes=5), freeze=False)
    seg.train()
    assert seg.model.training
    outs = seg(_rgb(b=2), depth=torch.rand(2, 1, 64, 64) * 255, all_outputs=True)
    assert len(outs) == 3 and all(o.shape == (2, 5, 64, 64) for o in outs)


def test_wrapper_refuses_other_models():
    with pytest.raises(ValueError, match="DFormer or GeminiFusion"):
        FrozenSegmenter(torch.nn.Linear(2, 2))
