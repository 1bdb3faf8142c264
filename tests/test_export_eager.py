"""Every exported graph against the eager models, not against the export wrappers (issue 17):
prompt + GeminiFusion and Recovery + DFormer (the NMF bases as a graph input), each at two sizes
other than the traced one (one of them with batch 2), and GeomPrompt / Recovery alone at the
camera size 480x640.

The eager side is the prompt module's own ``forward`` / ``forward_u8`` followed by
``FrozenSegmenter(...)(rgb, prompt=...)``; for DFormer the eager decoder is given the same bases
the graph receives, by replacing its basis draw.

The weights are filled so that a wrong graph cannot hide behind near-constant outputs: every
parameter of the prompt modules gets the parity fill (``fixtures/parity/fill_reference.py``)
with the last decoder layer scaled up, so the bounded correction ``s*tanh(delta)`` spans tens
of depth levels; GeminiFusion's classifier is calibrated to logits with unit spread over the
pixels and no class ahead everywhere. The tests check that (several classes win somewhere, the
prompt moves the logits by far more than the tolerance), then compare within a tolerance
tight against that spread.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from geomprompt.export.onnx import PromptOnnxModel, SegmentOnnxModel, export_onnx, onnx_session
from geomprompt.models import create_model
from geomprompt.models.segmenter import FrozenSegmenter

pytest.importorskip("onnxruntime")

PARITY = Path(__file__).parent / "fixtures" / "parity"
TINY = {"encoder": "vit_tiny_patch16_224", "residual_scale": 80.0}
#: (batch, height, width): neither is the traced 64x64, and one has batch 2.
CASES = [(1, 64, 96), (2, 96, 128)]
#: max|onnx - eager| <= RTOL * (1 + max|eager|): float32 rounding of a reordered graph (the
#: differences seen are about 2e-6 of that scale), far below the spread the weights give.
RTOL = 2e-5


def _fill_module():
    spec = importlib.util.spec_from_file_location("fill_reference", PARITY / "fill_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _prompt(name: str, image_size: int = 64) -> torch.nn.Module:
    """A prompt module with every parameter filled (the zero-initialised layers would hide
    paths) and a correction large enough to matter: ``delta`` of order 1, ``s = 80``."""
    model = create_model(name, image_size=image_size, **TINY).eval()
    fill = _fill_module()
    with torch.no_grad():
        for key, p in model.named_parameters():
            p.copy_(fill.fill_tensor(key, p.shape, p.dtype))
        model.decoder.conv3.weight.mul_(5.0)
        model.decoder.conv3.bias.mul_(5.0)
    return model


def _segmenter(name: str) -> FrozenSegmenter:
    """A tiny segmenter with the parity fill (layer scales near 1, so every block matters)."""
    fill = _fill_module()
    model = create_model(name, num_classes=4)
    state = {k: fill.fill_tensor(k, v.shape, v.dtype) for k, v in model.state_dict().items()}
    model.load_state_dict(state)
    return FrozenSegmenter(model).eval()


def _calibrated_geminifusion(prompt: torch.nn.Module) -> FrozenSegmenter:
    """GeminiFusion MiT-B0 with the parity fill, its classifier rescaled so that the logits
    spread by about 1 over the pixels of a calibration batch and shifted so that every class
    has mean 0 there (with the fill alone one class wins at every pixel)."""
    seg = _segmenter("geminifusion_mit_b0")
    pred = seg.model.decoder.linear_pred  # shared by both modalities' decoders
    rgb = torch.randn(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        spread = seg(rgb, prompt=prompt(rgb)[0]).std(dim=(0, 2, 3)).mean()
        pred.weight.div_(spread)
        pred.bias.div_(spread)
        pred.bias.sub_(seg(rgb, prompt=prompt(rgb)[0]).mean(dim=(0, 2, 3)))
    return seg


def _bases(dim: int, rank: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return F.normalize(torch.rand((1, dim, rank), generator=gen), dim=1)


def _bound(eager: torch.Tensor) -> float:
    return RTOL * (1.0 + float(eager.abs().max()))


def _check(out: np.ndarray, eager: torch.Tensor, what: str) -> None:
    ref = eager.numpy()
    assert out.shape == ref.shape, what
    diff = float(np.abs(out - ref).max())
    bound = _bound(eager)
    assert diff <= bound, f"{what}: max|onnx - eager| {diff:.3e} > {bound:.3e}"


def test_prompt_plus_geminifusion_graph_equals_eager(tmp_path):
    prompt = _prompt("geomprompt_vits16")
    seg = _calibrated_geminifusion(prompt)
    path = export_onnx(SegmentOnnxModel(prompt, seg), tmp_path / "gf.onnx", example_hw=(64, 64))
    sess = onnx_session(path)
    assert [i.name for i in sess.get_inputs()] == ["rgb"]
    for k, (b, h, w) in enumerate(CASES):
        what = f"geminifusion {b}x{h}x{w}"
        rgb = torch.randn(b, 3, h, w, generator=torch.Generator().manual_seed(10 + k))
        with torch.no_grad():
            p = prompt(rgb)[0]
            eager = seg(rgb, prompt=p)
            flat = seg(rgb, prompt=torch.zeros_like(p))
        assert eager.shape == (b, 4, h, w)
        # not near-constant: the logits spread over the pixels, several classes win somewhere
        # and the prompt moves them by far more than the tolerance
        assert float(eager.std(dim=(2, 3)).mean()) > 0.3, what
        assert len(eager.argmax(1).unique()) >= 3, what
        assert float((eager - flat).abs().mean()) > 100 * _bound(eager), what
        out = sess.run(None, {"rgb": rgb.numpy()})[0]
        _check(out, eager, what)
        agree = float((torch.from_numpy(out).argmax(1) == eager.argmax(1)).float().mean())
        assert agree >= 0.999, f"{what}: argmax agreement {agree:.4%}"


def test_recovery_plus_dformer_graph_with_bases_input_equals_eager(tmp_path, monkeypatch):
    prompt = _prompt("geomprompt_recovery_vits16")
    seg = _segmenter("dformer_tiny")
    wrapper = SegmentOnnxModel(prompt, seg, nmf_bases="input")
    path = export_onnx(wrapper, tmp_path / "df.onnx", example_hw=(64, 64))
    sess = onnx_session(path)
    assert [i.name for i in sess.get_inputs()] == ["rgb", "depth", "nmf_bases"]
    nmf = seg.model.decode_head.hamburger.ham
    current: dict[str, torch.Tensor] = {}
    calls = []

    def given_bases(batch, dim, device, dtype):
        calls.append(batch)
        return current["bases"].to(device, dtype).expand(batch * nmf.num_groups, -1, -1)

    monkeypatch.setattr(nmf, "build_bases", given_bases)
    for k, (b, h, w) in enumerate(CASES):
        gen = torch.Generator().manual_seed(20 + k)
        rgb = torch.randn(b, 3, h, w, generator=gen)
        depth = torch.rand(b, 1, h, w, generator=gen) * 255.0
        current["bases"] = _bases(512, nmf.rank, 30 + k)  # other bases at each size
        with torch.no_grad():
            eager = seg(rgb, prompt=prompt.forward_u8(rgb, depth)[0])
        assert eager.shape == (b, 4, h, w)
        feeds = {"rgb": rgb.numpy(), "depth": depth.numpy(), "nmf_bases": current["bases"].numpy()}
        _check(sess.run(None, feeds)[0], eager, f"dformer {b}x{h}x{w}")
    assert calls == [b for b, _, _ in CASES]  # eager used the given bases, once per call
    # the bases input is live: other bases move the graph's logits well beyond the tolerance
    feeds["nmf_bases"] = _bases(512, nmf.rank, 99).numpy()
    moved = float(np.abs(sess.run(None, feeds)[0] - eager.numpy()).max())
    assert moved > 1e-2, moved


@pytest.mark.parametrize("name", ["geomprompt_vits16", "geomprompt_recovery_vits16"])
def test_prompt_graph_at_480x640_equals_eager(tmp_path, name):
    """The prompt module alone, traced at 64x64 and run at the camera size 480x640 (the ViT's
    480x480 position grid resampled to 30x40 tokens in the graph, by timm in eager)."""
    prompt = _prompt(name, image_size=480)
    path = export_onnx(PromptOnnxModel(prompt), tmp_path / "p.onnx", example_hw=(64, 64))
    sess = onnx_session(path)
    gen = torch.Generator().manual_seed(40)
    rgb = torch.randn(1, 3, 480, 640, generator=gen)
    feeds = {"rgb": rgb.numpy()}
    if prompt.is_recovery:
        depth = torch.rand(1, 1, 480, 640, generator=gen) * 255.0
        feeds["depth"] = depth.numpy()
        run = lambda: prompt.forward_u8(rgb, depth)[0]  # noqa: E731
    else:
        run = lambda: prompt(rgb)[0]  # noqa: E731
    assert [i.name for i in sess.get_inputs()] == list(feeds)
    with torch.no_grad():
        eager = run()
        prompt.set_residual_scale(0.0)  # the prompt without its correction
        uncorrected = run()
        prompt.set_residual_scale(TINY["residual_scale"])
    assert eager.shape == (1, 3, 480, 640)
    assert float(eager.std()) > 0.1 and float((eager - uncorrected).abs().max()) > 0.5
    _check(sess.run(None, feeds)[0], eager, f"{name} 480x640")
