"""GeomPrompt and GeomPrompt-Recovery: parity with the authors' model, shapes, init, ablations."""

from __future__ import annotations

import ast
import importlib.util
import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from geomprompt.models import geomprompt as gp
from geomprompt.models.geomprompt import geomprompt_recovery_vits16, geomprompt_vits16
from geomprompt.models.prompt_parts import low_pass_projection

PARITY = Path(__file__).parent / "fixtures" / "parity"
BUILDERS = {
    "geomprompt_vits16": geomprompt_vits16,
    "geomprompt_recovery_vits16": geomprompt_recovery_vits16,
}
TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64}


def _fill_module():
    spec = importlib.util.spec_from_file_location("fill_reference", PARITY / "fill_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _meta(case: str) -> dict:
    meta = json.loads((PARITY / f"{case}.json").read_text())
    if isinstance(meta["keys"], str):
        meta["keys"] = ast.literal_eval(meta["keys"])
    return meta


@pytest.fixture(scope="module", params=sorted(BUILDERS))
def full_case(request):
    case = request.param
    meta = _meta(case)
    model = BUILDERS[case](residual_scale=meta["residual_scale"]).eval()
    return case, meta, model


def _max_rel(ours: torch.Tensor, ref: torch.Tensor) -> float:
    return float((ours - ref).abs().max() / ref.abs().max())


def test_state_dict_names_shapes_and_constant_buffers(full_case):
    _, meta, model = full_case
    sd = model.state_dict()
    assert {k: list(v.shape) for k, v in sd.items()} == meta["keys"]
    buffers = dict(model.named_buffers())
    for name, value in meta["constant_buffers"].items():
        assert name in buffers, f"{name} must be a buffer"
        if value != "module default":
            assert torch.allclose(buffers[name], torch.tensor(value, dtype=torch.float32))
    for i in (1, 2, 3):
        kernel = buffers[f"upsampler.blur{i}.weight"]
        assert kernel.shape == (1, 1, 5, 5)
        assert kernel.sum().item() == pytest.approx(1.0, abs=1e-6)
        assert torch.allclose(kernel[0, 0], kernel[0, 0].T)  # separable Gaussian


def test_parameter_counts(full_case):
    case, _, model = full_case
    millions = sum(p.numel() for p in model.parameters()) / 1e6
    expected = {"geomprompt_vits16": 23.41, "geomprompt_recovery_vits16": 23.68}[case]
    assert round(millions, 2) == expected
    assert model.family == "geomprompt"
    assert model.is_recovery == (case == "geomprompt_recovery_vits16")


def test_parity_with_authors_model(full_case):
    case, meta, model = full_case
    fill = _fill_module()
    state = {
        k: v if k in meta["constant_buffers"] else fill.fill_tensor(k, v.shape, v.dtype)
        for k, v in model.state_dict().items()
    }
    model.load_state_dict(state, strict=True)
    model.set_residual_scale(meta["residual_scale"])
    ref = load_file(PARITY / f"{case}.safetensors")
    with torch.no_grad():
        if model.is_recovery:
            outputs = model(ref["rgb"], ref["depth"])
        else:
            outputs = model(ref["rgb"])
    for name, ours in zip(("prompt", "delta", "raw"), outputs):
        assert ours.shape == ref[name].shape, name
        assert _max_rel(ours, ref[name]) <= 1e-4, name


# --------------------------------------------------------------------------- tiny models
def _rgb(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


def test_geomprompt_any_size_and_tanh_bound():
    torch.manual_seed(0)
    model = geomprompt_vits16(**TINY).eval()
    with torch.no_grad():
        model.decoder.conv3.bias.fill_(3.0)  # drive tanh towards saturation: the bound is tight
    for h, w in [(96, 128), (48, 64), (32, 80)]:
        for s in (5.0, 80.0):
            model.set_residual_scale(s)
            with torch.no_grad():
                prompt, delta, raw = model(_rgb(2, h, w))
            assert prompt.shape == (2, 3, h, w) and raw.shape == (2, 3, h, w)
            assert delta.shape == (2, 1, h // 8, w // 8)
            assert (raw - 127.5).abs().max() <= s + 1e-4
            assert (raw - 127.5).max() > 0.9 * s
            assert torch.equal(raw[:, 0], raw[:, 1]) and torch.equal(raw[:, 0], raw[:, 2])


def test_residual_scale_setter_changes_the_bound():
    torch.manual_seed(0)
    model = geomprompt_vits16(**TINY).eval()
    assert float(model.residual_scale) == 15.0
    rgb = _rgb(1, 64, 64)
    with torch.no_grad():
        _, _, raw15 = model(rgb)
        model.set_residual_scale(60.0)
        _, _, raw60 = model(rgb)
    assert float(model.residual_scale) == 60.0
    torch.testing.assert_close(raw60 - 127.5, 4.0 * (raw15 - 127.5), rtol=1e-4, atol=1e-4)


def test_recovery_starts_as_identity_on_the_depth():
    torch.manual_seed(0)
    model = geomprompt_recovery_vits16(residual_scale=40.0, **TINY).eval()
    assert model.decoder.conv3.weight.abs().max() == 0 and model.decoder.conv3.bias.abs().max() == 0
    depth_u8 = torch.randint(0, 256, (2, 1, 48, 80), dtype=torch.uint8)
    with torch.no_grad():
        prompt, delta, raw = model.forward_u8(_rgb(2, 48, 80), depth_u8)
        x = torch.randn(2, 3, 48, 80)
        adapted = model.adapter(x)
    assert delta.abs().max() == 0
    torch.testing.assert_close(raw, depth_u8.float().expand(-1, 3, -1, -1), rtol=0, atol=1e-3)
    assert torch.equal(adapted, x)  # PromptAdapter is the identity at init
    normalised = (raw / 255 - 0.48) / 0.28
    torch.testing.assert_close(prompt, low_pass_projection(normalised, 2))
    # forward() takes the normalised depth; forward_u8 is only the conversion.
    depth_norm = (depth_u8.float().expand(-1, 3, -1, -1) / 255 - 0.48) / 0.28
    with torch.no_grad():
        again = model(_rgb(2, 48, 80), depth_norm)
    torch.testing.assert_close(again[2], raw)


def test_recovery_depth_branch_starts_at_the_tokens_scale():
    """At initialisation the fuser sees the depth features at about the scale of the RGB tokens
    beside them (not 1/50 of it, where the first corrections would be learned from RGB alone)."""
    torch.manual_seed(0)
    model = geomprompt_recovery_vits16(**TINY).eval()
    depth_u8 = torch.randint(0, 256, (2, 1, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        tokens = model.encode_rgb(_rgb(2, 64, 64))
        features = model.depth_encoder(model.normalise_depth(depth_u8))
    assert features.shape[-2:] == tokens.shape[-2:]
    assert 0.3 < float(features.std() / tokens.std()) < 3.0
    assert all(float(c.bias.abs().max()) == 0 for c in model.depth_encoder.net[::2])


def test_recovery_without_refinement_is_the_bounded_correction_alone():
    """Without the adapter and the low-pass, the prompt is the corrected depth itself: good depth
    can only move by the bound ``s``."""
    torch.manual_seed(0)
    model = geomprompt_recovery_vits16(residual_scale=20.0, use_adapter=False, use_lowpass=False,
                                       **TINY).eval()  # fmt: skip
    with torch.no_grad():
        model.decoder.conv3.weight.normal_(0, 1.0)
        model.adapter.conv3.weight.normal_(0, 1.0)  # a trained-looking adapter is not applied
    depth_u8 = torch.randint(30, 220, (2, 1, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        prompt, _, raw = model.forward_u8(_rgb(2, 64, 64), depth_u8)
    change = raw - depth_u8.float()
    assert float(change.abs().max()) <= 20.0 + 1e-4 and float(change.abs().max()) > 1.0
    torch.testing.assert_close(prompt, (raw / 255 - 0.48) / 0.28)


def test_recovery_correction_is_bounded_and_clamped():
    torch.manual_seed(0)
    model = geomprompt_recovery_vits16(residual_scale=30.0, **TINY).eval()
    depth = torch.full((1, 1, 64, 64), 240, dtype=torch.uint8)
    depth[..., :32] = 10
    with torch.no_grad():
        model.decoder.conv3.bias.fill_(5.0)  # correction ~ +30 everywhere
        _, _, raw = model.forward_u8(_rgb(1, 64, 64), depth)
    assert raw.max() <= 255 and raw.min() >= 0
    assert raw[..., 32:].min() == 255  # 240 + 30 clamped
    # Away from the borders (the fixed blur zero-pads), the correction is s * tanh(5) ~ +30.
    interior = raw[..., 16:48, 16:32]
    torch.testing.assert_close(interior, torch.full_like(interior, 40.0), atol=0.05, rtol=0)


def _perturbed_pair(**switch):
    torch.manual_seed(0)
    base = geomprompt_vits16(**TINY).eval()
    with torch.no_grad():
        base.decoder.conv3.weight.normal_(0, 0.5)
        base.adapter.conv3.weight.normal_(0, 0.5)
        base.adapter.conv3.bias.normal_(0, 0.5)
    other = geomprompt_vits16(**TINY, **switch).eval()
    other.load_state_dict(base.state_dict())
    return base, other


def test_ablation_no_adapter():
    base, other = _perturbed_pair(use_adapter=False)
    rgb = _rgb(1, 64, 96)
    with torch.no_grad():
        p_base, _, raw = base(rgb)
        p_other, _, raw_other = other(rgb)
    torch.testing.assert_close(raw, raw_other)
    normalised = (raw / 255 - 0.48) / 0.28
    torch.testing.assert_close(p_other, low_pass_projection(normalised, 2))
    torch.testing.assert_close(p_base, low_pass_projection(base.adapter(normalised), 2))
    assert (p_base - p_other).abs().max() > 1e-3
    assert not any(p.requires_grad for p in other.adapter.parameters())


def test_ablation_no_lowpass():
    base, other = _perturbed_pair(use_lowpass=False)
    rgb = _rgb(1, 64, 96)
    with torch.no_grad():
        p_base, _, raw = base(rgb)
        p_other, _, _ = other(rgb)
        adapted = base.adapter((raw / 255 - 0.48) / 0.28)
    torch.testing.assert_close(p_other, adapted)
    expected = F.interpolate(F.avg_pool2d(adapted, 2), size=(64, 96), mode="bilinear")
    torch.testing.assert_close(p_base, expected)
    assert (p_base - p_other).abs().max() > 1e-4


def _loss(model, rgb):
    if model.is_recovery:
        depth = torch.randint(0, 256, (rgb.shape[0], 1, *rgb.shape[-2:]), dtype=torch.uint8)
        prompt, delta, raw = model.forward_u8(rgb, depth)
    else:
        prompt, delta, raw = model(rgb)
    target = torch.randn_like(prompt, generator=None)
    return (prompt - target).square().mean() + delta.abs().mean() + 1e-3 * raw.mean()


@pytest.mark.parametrize("builder", [geomprompt_vits16, geomprompt_recovery_vits16])
@pytest.mark.parametrize("freeze", [False, True])
def test_forward_backward_gradients(builder, freeze):
    torch.manual_seed(0)
    model = builder(freeze_encoder=freeze, **TINY).train()
    with torch.no_grad():  # move off the zero inits so every branch carries gradient
        model.decoder.conv3.weight.normal_(0, 0.1)
        model.adapter.conv3.weight.normal_(0, 0.1)
    _loss(model, _rgb(2, 64, 64)).backward()
    for name, p in model.named_parameters():
        if name.startswith("encoder."):
            assert p.requires_grad != freeze, name
        if not p.requires_grad:
            assert p.grad is None, name
            continue
        if name.startswith("encoder.") and ("cls_token" in name or name.startswith("encoder.norm")):
            continue  # the class token is dropped before the decoder (reaches it only via attention)
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name
    groups = {n.split(".")[0] for n, p in model.named_parameters() if p.grad is not None}
    expected = {"decoder", "adapter"} | (set() if freeze else {"encoder"})
    if model.is_recovery:
        expected |= {"depth_encoder", "fuser"}
    assert groups == expected


def test_recovery_at_init_only_the_last_decoder_conv_learns():
    torch.manual_seed(0)
    model = geomprompt_recovery_vits16(**TINY).train()
    _loss(model, _rgb(2, 64, 64)).backward()
    assert model.decoder.conv3.weight.grad.abs().max() > 0
    assert model.decoder.conv1.weight.grad.abs().max() == 0  # blocked by the zero conv3


def test_input_validation():
    model = geomprompt_vits16(**TINY).eval()
    with pytest.raises(ValueError, match="multiple of 16"):
        model(_rgb(1, 64, 72))
    with pytest.raises(ValueError, match=r"\(B,3,H,W\)"):
        model(torch.randn(1, 1, 64, 64))
    rec = geomprompt_recovery_vits16(**TINY).eval()
    with pytest.raises(ValueError, match="does not match"):
        rec(_rgb(1, 64, 64), torch.zeros(1, 3, 32, 32))
    with pytest.raises(ValueError, match="forward_u8"):
        rec(_rgb(1, 64, 64), torch.zeros(1, 1, 64, 64, dtype=torch.uint8))
    fixed = geomprompt_vits16(dynamic_img_size=False, **TINY).eval()
    with torch.no_grad():
        assert fixed(_rgb(1, 64, 64))[0].shape == (1, 3, 64, 64)
    with pytest.raises(ValueError, match="dynamic_img_size=True"):
        fixed(_rgb(1, 32, 64))
    with pytest.raises(TypeError, match="unknown GeomPrompt option"):
        geomprompt_vits16(residual_sclae=3.0)
    with pytest.raises(ValueError, match="patch size"):
        geomprompt_vits16(encoder="vit_small_patch14_dinov2")


def test_pretrained_without_local_weights_raises_clearly(monkeypatch):
    monkeypatch.setattr(gp, "_cached_timm_weights", lambda name: None)
    with pytest.raises(FileNotFoundError, match="huggingface-cli download timm/"):
        geomprompt_vits16(pretrained=True, **TINY)
    with pytest.raises(FileNotFoundError, match="looked for"):
        geomprompt_vits16(pretrained=True, pretrained_file="/nonexistent/model.safetensors", **TINY)


def test_pretrained_file_loads_encoder_weights(tmp_path):
    import timm
    from safetensors.torch import save_file

    torch.manual_seed(3)
    vit = timm.create_model("vit_tiny_patch16_224", num_classes=0, global_pool="", img_size=64)
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in vit.state_dict().items()}, str(path))
    torch.manual_seed(4)
    model = geomprompt_vits16(pretrained=True, pretrained_file=path, **TINY)
    for name, value in vit.state_dict().items():
        assert torch.equal(model.encoder.state_dict()[name], value), name


def test_registered_through_create_model():
    pytest.importorskip("geomprompt.models.dformer")
    pytest.importorskip("geomprompt.models.geminifusion")
    from geomprompt.models import create_model, list_models

    assert {"geomprompt_vits16", "geomprompt_recovery_vits16"} <= set(list_models("geomprompt"))
    model = create_model("geomprompt_recovery_vits16", residual_scale=40.0, **TINY)
    assert model.is_recovery and float(model.residual_scale) == 40.0


@pytest.mark.parametrize("builder", [geomprompt_vits16, geomprompt_recovery_vits16])
def test_input_scale_runs_the_vit_on_an_upsampled_image(builder):
    torch.manual_seed(0)
    model = builder(input_scale=2, scale_size=64, residual_scale=30.0, **TINY).eval()
    with torch.no_grad():
        model.decoder.conv3.bias.fill_(3.0)
    seen = []
    model.encoder.patch_embed.register_forward_hook(lambda m, i, o: seen.append(i[0].shape))
    rgb = _rgb(2, 48, 64)
    args = (rgb,) if builder is geomprompt_vits16 else (rgb, torch.zeros(2, 3, 48, 64))
    with torch.no_grad():
        prompt, delta, raw = model(*args)
    assert seen[-1][-2:] == (96, 128)  # the ViT saw the image upsampled x2
    assert prompt.shape == (2, 3, 48, 64) and raw.shape == (2, 3, 48, 64)
    assert delta.shape == (2, 1, 12, 16)  # twice the x1 resolution of H/8
    if builder is geomprompt_vits16:
        assert (raw - 127.5).abs().max() <= 30.0 + 1e-4 and (raw - 127.5).max() > 25.0
    with pytest.raises(ValueError, match="input_scale"):
        builder(input_scale=0, **TINY)


def test_input_scale_is_resolved_against_the_frame_size():
    # sabotage: scale_for returning self.input_scale fed the ViT 1280x960 at a 640x480 frame
    # (the demo's GeminiFusion GeomPrompt: x2 for its 96x128 training images)
    model = geomprompt_vits16(encoder="vit_tiny_patch16_224", image_size=64, input_scale=2,
                              scale_size=128)  # fmt: skip
    assert model.scale_for((96, 128)) == 2 and model.scale_for((48, 64)) == 2
    assert model.scale_for((480, 640)) == 1 and model.scale_for((128, 160)) == 1
    assert geomprompt_vits16(input_scale=4, scale_size=128, **TINY).scale_for((192, 256)) == 2
    # without scale_size (checkpoints from before it): image_size // input_scale, the demo's rule
    old = geomprompt_vits16(input_scale=2, **TINY)  # image_size 64: trained at 32 on a side
    assert old.scale_for((24, 32)) == 2 and old.scale_for((480, 640)) == 1
    seen = []

    def tokens(x: torch.Tensor) -> torch.Tensor:  # what the ViT is fed, without its cost
        seen.append(x.shape)
        n = model.encoder.num_prefix_tokens + (x.shape[-2] // 16) * (x.shape[-1] // 16)
        return torch.zeros(x.shape[0], n, model.encoder.embed_dim)

    model.encoder.forward_features = tokens
    with torch.no_grad():
        prompt, delta, raw = model.eval()(_rgb(1, 480, 640))
    assert seen[-1][-2:] == (480, 640)
    assert raw.shape == (1, 3, 480, 640) and delta.shape == (1, 1, 60, 80)


def test_input_scale_recovery_still_starts_as_identity():
    model = geomprompt_recovery_vits16(input_scale=2, **TINY).eval()
    depth_u8 = torch.randint(0, 256, (1, 1, 32, 48), dtype=torch.uint8)
    with torch.no_grad():
        _, _, raw = model.forward_u8(_rgb(1, 32, 48), depth_u8)
    torch.testing.assert_close(raw, depth_u8.float().expand(-1, 3, -1, -1), rtol=0, atol=1e-3)


@pytest.mark.parametrize(
    ("name", "method", "wrap"),
    [
        ("geomprompt_vits16", "geomprompt", "model"),
        ("geomprompt_recovery_vits16", "recovery", None),
    ],
)
def test_the_authors_pth_prompt_checkpoints_load(tmp_path, name, method, wrap):
    # sabotage: load_prompt without its .pth branch said "is not a geomprompt checkpoint";
    # the method read as geomprompt always (no depth_encoder test) failed the Recovery case
    from geomprompt.models import create_model
    from geomprompt.models.io import CheckpointError, PromptMethodError, load_prompt

    torch.manual_seed(0)
    tiny = {"encoder": "vit_tiny_patch16_224", "image_size": 64, "residual_scale": 33.0}
    model = create_model(name, **tiny).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.05)
    state = {f"module.{k}": v for k, v in model.state_dict().items()}  # as DataParallel saved it
    path = tmp_path / "authors.pth"
    torch.save({wrap: state, "epoch": 299} if wrap else state, path)
    loaded = load_prompt(path)
    assert loaded.method == method and loaded.segmenter is None
    assert loaded.info["prompt_checkpoint"] == str(path)
    module = loaded.module
    assert module.model_kwargs["encoder"] == "vit_tiny_patch16_224"
    assert module.model_kwargs["image_size"] == 64
    assert float(module.residual_scale) == 33.0
    rgb = torch.randn(1, 3, 32, 48)
    args = (rgb,) if method == "geomprompt" else (rgb, torch.randn(1, 3, 32, 48))
    with torch.no_grad():
        assert torch.equal(module(*args)[0], model(*args)[0])
    other = "recovery" if method == "geomprompt" else "geomprompt"
    with pytest.raises(PromptMethodError, match="pass it as"):
        load_prompt(path, other)
    torch.save({"model": {"backbone.weight": torch.zeros(2)}}, tmp_path / "seg.pth")
    with pytest.raises(CheckpointError, match="holds no GeomPrompt module"):
        load_prompt(tmp_path / "seg.pth")
