"""ONNX export of GeomPrompt + DFormerv2 (issue 19), verified in onnxruntime against the eager
models at two sizes other than the traced one (one with batch 2), with the NMF bases as a graph
input so that both sides use the same bases.

DFormerv2 reads depth only inside attention (the geometry prior): the check also shows that the
prompt reaches the graph's logits through that path.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from geomprompt.export.onnx import SegmentOnnxModel, export_onnx, onnx_session
from geomprompt.models import create_model
from geomprompt.models.segmenter import FrozenSegmenter

pytest.importorskip("onnxruntime")

PARITY = Path(__file__).parent / "fixtures" / "parity"
TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64, "residual_scale": 80.0}
CASES = [(1, 64, 96), (2, 96, 128)]


def _filled_v2() -> FrozenSegmenter:
    spec = importlib.util.spec_from_file_location("fill_reference", PARITY / "fill_reference.py")
    fill = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fill)
    model = create_model("dformerv2_tiny", num_classes=5, decoder_channels=64)
    state = model.state_dict()
    keep = {k for k in state if "Geo." in k or "relative_position" in k}  # fixed buffers
    model.load_state_dict(
        {k: v if k in keep else fill.fill_tensor(k, v.shape, v.dtype) for k, v in state.items()}
    )
    return FrozenSegmenter(model).eval()


def _prompt() -> torch.nn.Module:
    model = create_model("geomprompt_vits16", **TINY).eval()
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():  # the zero-initialised last layer would make the prompt constant
        for p in model.parameters():
            if not p.any():
                p.copy_(0.05 * torch.randn(p.shape, generator=gen))
    return model


def test_prompt_plus_dformerv2_graph_equals_eager(tmp_path, monkeypatch):
    prompt, seg = _prompt(), _filled_v2()
    path = export_onnx(
        SegmentOnnxModel(prompt, seg, nmf_bases="input"), tmp_path / "v2.onnx", example_hw=(64, 64)
    )
    sess = onnx_session(path)
    assert [i.name for i in sess.get_inputs()] == ["rgb", "nmf_bases"]
    nmf = seg.model.decode_head.hamburger.ham
    current: dict[str, torch.Tensor] = {}

    def given_bases(batch, dim, device, dtype):
        return current["bases"].to(device, dtype).expand(batch * nmf.num_groups, -1, -1)

    monkeypatch.setattr(nmf, "build_bases", given_bases)
    dim = seg.model.decode_head.hamburger.ham_in.conv.out_channels
    for k, (b, h, w) in enumerate(CASES):
        gen = torch.Generator().manual_seed(40 + k)
        rgb = torch.randn(b, 3, h, w, generator=gen)
        current["bases"] = F.normalize(torch.rand((1, dim, nmf.rank), generator=gen), dim=1)
        with torch.no_grad():
            p = prompt(rgb)[0]
            eager = seg(rgb, prompt=p)
            flat = seg(rgb, prompt=torch.zeros_like(p))
        assert eager.shape == (b, 5, h, w)
        feeds = {"rgb": rgb.numpy(), "nmf_bases": current["bases"].numpy()}
        out = sess.run(None, feeds)[0]
        ref = eager.numpy()
        bound = 1e-4 + 1e-4 * float(np.abs(ref).max())
        diff = float(np.abs(out - ref).max())
        assert diff <= bound, f"{b}x{h}x{w}: max|onnx - eager| {diff:.3e} > {bound:.3e}"
        # the prompt reaches the logits (through the attention decay only), and the graph
        # follows it: a flat prompt moves the logits far more than graph and eager differ
        moved = float((flat - eager).abs().max())
        assert moved > 50 * diff, (moved, diff)
