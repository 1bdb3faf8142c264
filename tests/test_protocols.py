"""Each inference protocol's resize / flip / merge against an independent computation.

The expected values are written from the official code paths (DFormer ``evaluate_msf``, the
authors' ``evaluate.py::predict``, GeminiFusion's single-scale pass) directly, with the depth in
each segmenter's *normalised* space as those codes handle it.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from geomprompt.evaluation.protocols import (
    DFORMER_SCALES,
    default_protocol,
    make_protocol,
    predict,
)

K = 4


class TinyNet(nn.Module):
    """A deterministic segmenter-like net on (rgb, normalised depth); ``stride`` 4 mimics
    GeminiFusion's 1/4-resolution logits."""

    def __init__(self, stride: int = 1) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.conv = nn.Conv2d(4, K, 5, stride=stride, padding=2)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(self.conv.weight.shape, generator=g))
            self.conv.bias.copy_(torch.randn(K, generator=g))

    def forward(self, rgb: torch.Tensor, depth_norm: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([rgb, depth_norm[:, :1]], 1))


def _norm(d: torch.Tensor) -> torch.Tensor:
    return (d / 255.0 - 0.48) / 0.28


def _inputs(h: int = 37, w: int = 53) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    rgb = torch.randn(1, 3, h, w, generator=g)
    depth = torch.rand(1, 1, h, w, generator=g) * 255
    return rgb, depth


def _u8_forward(net: nn.Module):
    return lambda rgb, depth: net(rgb, _norm(depth))


def test_defaults_and_validation() -> None:
    assert default_protocol("dformer") == "dformer"
    assert default_protocol("geminifusion") == "geminifusion"
    p = make_protocol("dformer")
    assert p.scales == DFORMER_SCALES and p.flip and p.num_passes == 10
    assert make_protocol("geminifusion").short_side == 480
    assert make_protocol("geminifusion", short_side=64).short_side == 64
    assert make_protocol("single").num_passes == 1
    assert make_protocol("authors", scales=[1.0], flip=False).num_passes == 1
    with pytest.raises(ValueError, match="unknown protocol"):
        make_protocol("mmseg")
    with pytest.raises(ValueError, match="short-side"):
        make_protocol("dformer", short_side=320)
    with pytest.raises(ValueError, match="positive"):
        make_protocol("dformer", scales=[0.0])


def test_dformer_protocol_matches_the_official_msf_loop() -> None:
    net = TinyNet()
    rgb, depth = _inputs()
    got = predict(_u8_forward(net), rgb, depth, "dformer")
    # DFormer utils/val_mm.py::evaluate_msf, with the normalised depth as modal_x.
    _, _, h, w = rgb.shape
    images = [rgb, _norm(depth)]
    expected = torch.zeros(1, K, h, w)
    for s in DFORMER_SCALES:
        nh, nw = int(math.ceil(int(s * h) / 32)) * 32, int(math.ceil(int(s * w) / 32)) * 32
        scaled = [F.interpolate(x, (nh, nw), mode="bilinear", align_corners=True) for x in images]
        logits = F.interpolate(net(*scaled), (h, w), mode="bilinear", align_corners=True)
        expected += logits.softmax(1)
        flipped = [x.flip(3) for x in scaled]
        logits = torch.flip(net(*flipped), dims=(3,))
        logits = F.interpolate(logits, (h, w), mode="bilinear", align_corners=True)
        expected += logits.softmax(1)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    assert got.shape == (1, K, h, w)
    assert torch.allclose(got.sum(1), torch.full((1, h, w), 10.0), atol=1e-4)


def test_authors_protocol_matches_their_predict() -> None:
    net = TinyNet()
    rgb, depth = _inputs()
    got = predict(_u8_forward(net), rgb, depth, "authors")
    # kja7/geomprompt evaluate.py::predict: the normalised depth is resized, padded with 0 (in
    # normalised space), logits resized to the padded size, cropped, un-flipped, resized back.
    _, _, h, w = rgb.shape
    depth_n = _norm(depth)
    expected = torch.zeros(1, K, h, w)
    for s in DFORMER_SCALES:
        size = (max(1, int(h * s)), max(1, int(w * s)))
        r = F.interpolate(rgb, size=size, mode="bilinear", align_corners=False)
        d = F.interpolate(depth_n, size=size, mode="bilinear", align_corners=False)
        for flip in (False, True):
            image, geometry = (r.flip(-1), d.flip(-1)) if flip else (r, d)
            pad = (0, (-size[1]) % 32, 0, (-size[0]) % 32)
            image, geometry = F.pad(image, pad), F.pad(geometry, pad)
            logits = F.interpolate(
                net(image, geometry), size=image.shape[-2:], mode="bilinear", align_corners=False
            )
            logits = logits[..., : size[0], : size[1]]
            if flip:
                logits = logits.flip(-1)
            logits = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
            expected += logits.softmax(1)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_geminifusion_protocol_is_one_bicubic_pass() -> None:
    net = TinyNet(stride=4)
    rgb, depth = _inputs(64, 96)  # the data transform already made the sides /32
    calls = []

    def forward(x, d):
        calls.append(tuple(x.shape[-2:]))
        return net(x, d / 255.0)  # GeminiFusion's depth convention: d/255

    got = predict(forward, rgb, depth, "geminifusion")
    low = net(rgb, depth / 255.0)
    assert low.shape[-2:] == (16, 24)
    expected = F.interpolate(low, size=(64, 96), mode="bicubic", align_corners=False).softmax(1)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    assert calls == [(64, 96)]


def test_single_protocol_pads_to_32_and_crops() -> None:
    net = TinyNet()
    rgb, depth = _inputs(40, 50)
    seen = []

    def forward(x, d):
        seen.append((x, d))
        return net(x, _norm(d))

    got = predict(forward, rgb, depth, "single")
    x, d = seen[0]
    assert x.shape[-2:] == (64, 64)
    assert torch.all(x[..., 40:, :] == 0) and torch.all(d[..., :, 50:] == 0)
    full = net(F.pad(rgb, (0, 14, 0, 24)), _norm(F.pad(depth, (0, 14, 0, 24))))
    torch.testing.assert_close(got, full[..., :40, :50].softmax(1), rtol=1e-5, atol=1e-6)


def test_passes_sizes_flips_and_recomputed_prompt() -> None:
    rgb, _ = _inputs(50, 70)
    record = []

    def prompt_forward(x, d):
        assert d is None  # a GeomPrompt source needs no depth; it is recomputed from x
        record.append(x.clone())
        return x[:, :1].repeat(1, K, 1, 1) * torch.arange(K).view(1, K, 1, 1)

    predict(prompt_forward, rgb, None, "dformer")
    sizes = [tuple(r.shape[-2:]) for r in record]
    assert sizes == [
        (math.ceil(int(s * 50) / 32) * 32, math.ceil(int(s * 70) / 32) * 32)
        for s in DFORMER_SCALES
        for _ in range(2)
    ]
    for plain, flipped in zip(record[::2], record[1::2]):
        assert torch.equal(flipped, plain.flip(-1))
    record.clear()
    predict(prompt_forward, rgb, None, "authors")
    assert len(record) == 10
    assert [tuple(r.shape[-2:]) for r in record[:2]] == [(32, 64), (32, 64)]  # 25x35 padded


def test_authors_protocol_pads_depth_with_normalised_zero() -> None:
    rgb, depth = _inputs(40, 50)
    seen = []
    predict(lambda x, d: seen.append(d) or x[:, :1].repeat(1, K, 1, 1), rgb, depth, "authors")
    d = seen[4]  # scale 1.0, no flip: 40x50 padded to 64x64
    assert d.shape[-2:] == (64, 64)
    assert torch.allclose(d[..., 40:, :], torch.tensor(0.48 * 255))
    assert torch.allclose(_norm(d[..., :, 50:]), torch.tensor(0.0), atol=1e-6)


def test_real_tiny_dformer_under_the_dformer_protocol() -> None:
    from geomprompt.models import create_model
    from geomprompt.models.segmenter import FrozenSegmenter

    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=3, decoder_channels=32))
    rgb, depth = _inputs(33, 47)
    scales = (0.75, 1.25)

    def forward(x, d):
        return seg.forward_native(seg.rgb_input(x), seg.depth_input_from_u8(d))

    torch.manual_seed(5)
    got = predict(forward, rgb, depth, make_protocol("dformer", scales=scales))
    torch.manual_seed(5)  # the NMF bases are drawn in the same order below
    expected = torch.zeros(1, 3, 33, 47)
    for s in scales:
        size = (math.ceil(int(s * 33) / 32) * 32, math.ceil(int(s * 47) / 32) * 32)
        x = F.interpolate(rgb, size, mode="bilinear", align_corners=True)
        d = F.interpolate(depth, size, mode="bilinear", align_corners=True)
        for flip in (False, True):
            xi, di = (x.flip(3), d.flip(3)) if flip else (x, d)
            with torch.no_grad():
                logits = seg(xi, depth=di)
            logits = logits.flip(3) if flip else logits
            logits = F.interpolate(logits, (33, 47), mode="bilinear", align_corners=True)
            expected += logits.softmax(1)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    assert got.dtype == torch.float32


def test_predict_rejects_mismatched_depth() -> None:
    rgb, depth = _inputs(32, 32)
    with pytest.raises(ValueError, match="RGB size"):
        predict(lambda x, d: x, rgb, depth[..., :16], "single")
