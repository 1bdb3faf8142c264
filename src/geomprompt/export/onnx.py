"""ONNX export of GeomPrompt (alone, or with its frozen segmenter) through tracing-friendly wrappers.

Exports the prompt modules of "GeomPrompt" (authors' code kja7/geomprompt, MIT licence) and the
frozen DFormer (VCIP-RGBD/DFormer, MIT) / GeminiFusion (JiaDingCN/GeminiFusion, MIT) segmenters.
Following segment-anything's ``SamOnnxModel``, the real models are not contorted for export:
small wrapper modules re-express the few parts a tracer cannot follow, reusing the models' own
submodules and weights.

* timm's ``dynamic_img_size`` resamples the ViT position embedding with
  ``F.interpolate(mode="bicubic", antialias=True)``, which the TorchScript exporter rejects and
  whose ``dynamo=True`` translation (an antialiased cubic ``Resize``) onnxruntime computes
  differently from PyTorch (measured: 0.1 max error on the prompt). :class:`TraceableViT`
  computes the same resampling as two small interpolation matrices built from the input shape
  (``arange`` arithmetic), so the graph has dynamic H and W and matches eager to ~1e-6.
* DFormer's decoder draws fresh random NMF bases on every forward (``torch.rand``). An exported
  graph cannot reproduce PyTorch's RNG stream, so the wrapper makes the bases explicit: either a
  fixed, seeded tensor stored in the graph (``nmf_bases="fixed"``, the default: deterministic
  output) or a graph input ``nmf_bases (1,D,R)`` (``nmf_bases="input"``: draw your own per call,
  e.g. ``rand`` then L2-normalise over dim 1). Verification feeds eager the same bases, so the
  tolerance check measures the export alone; :func:`nmf_bases_spread` reports how much the
  official per-call redraw itself moves the logits, for comparison.

Exporter choice (torch 2.14, measured on tiny models): the legacy TorchScript exporter
(``dynamo=False``, used here) exports these wrappers in seconds with symbolic H and W and matches
eager to ~1e-7. Without the wrappers it fails on timm's ``_upsample_bicubic2d_aa`` and on
DFormer's ``adaptive_avg_pool2d`` of a dynamic input (:class:`TraceableOps` re-expresses the
latter). ``dynamo=True`` exports the raw models too (GeminiFusion matches eager; DFormer's
``torch.rand`` becomes an in-graph random op, so it cannot match a seeded eager run; timm's
antialiased resize gives a 0.1 prompt error in onnxruntime), but takes ~45 s for a tiny
DFormer or GeminiFusion against ~5 s; ``export_onnx(..., dynamo=True)`` remains available.
"""

from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geomprompt.models.ham_head import NMF2D

__all__ = [
    "PromptOnnxModel",
    "SegmentOnnxModel",
    "TraceableOps",
    "TraceableViT",
    "bicubic_aa_matrix",
    "export_onnx",
    "nmf_bases_spread",
    "onnx_session",
    "seeded_bases",
    "verify_onnx",
]

#: Default verification tolerance: ``max|onnx - eager| <= ATOL + RTOL * max|eager|``.
ATOL: float = 1e-4
RTOL: float = 1e-4


def _cubic_aa(x: Tensor, a: float = -0.5) -> Tensor:
    """The antialiasing cubic kernel of PyTorch (Keys, a=-0.5, as PIL), support |x| < 2."""
    x = x.abs()
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = (((x - 5) * x + 8) * x - 4) * a
    return torch.where(x < 1, near, torch.where(x < 2, far, torch.zeros_like(x)))


def bicubic_aa_matrix(n_in: int, out_like: Tensor) -> Tensor:
    """Interpolation matrix ``(n_out, n_in)`` equal to ``F.interpolate(mode="bicubic",
    antialias=True, align_corners=False)`` along one axis, where ``n_out = out_like.numel()``.

    ``out_like`` is any 1-D tensor of the output length (an ``arange`` over a traced size), so
    the matrix stays symbolic in the output size when traced.
    """
    i = torch.arange(out_like.shape[0], dtype=torch.float32, device=out_like.device)
    n_out = i.new_full((), 1.0) * out_like.shape[0]
    scale = n_in / n_out
    support = torch.clamp(scale, min=1.0)
    j = torch.arange(n_in, dtype=torch.float32, device=out_like.device)
    center = (i + 0.5) * scale
    w = _cubic_aa((j[None, :] + 0.5 - center[:, None]) / support)
    return w / w.sum(dim=1, keepdim=True)


class TraceableViT(nn.Module):
    """A timm ``VisionTransformer`` as a token grid, tracing-friendly: ``(B,3,H,W) ->
    (B,C,H/p,W/p)``.

    Computes what ``vit.forward_features`` computes with ``dynamic_img_size=True`` (patch
    embedding, position embedding resampled from the built grid with antialiased bicubic, prefix
    tokens, blocks, final norm), then drops the prefix tokens. Shares ``vit``'s weights.

    Args:
        vit: a timm VisionTransformer (absolute position embedding, conv patch embedding).
    """

    def __init__(self, vit: nn.Module) -> None:
        super().__init__()
        pe = getattr(vit, "patch_embed", None)
        if pe is None or not isinstance(getattr(pe, "proj", None), nn.Conv2d):
            raise ValueError(
                f"{type(vit).__name__} is not a timm VisionTransformer with a conv patch embedding"
            )
        if getattr(vit, "pos_embed", None) is None:
            raise ValueError("TraceableViT needs a ViT with an absolute position embedding")
        self.vit = vit
        self.prefix = int(vit.num_prefix_tokens)
        self.no_embed_class = bool(getattr(vit, "no_embed_class", False))
        self.grid = tuple(int(g) for g in pe.grid_size)

    def _pos_grid(self, h_like: Tensor, w_like: Tensor) -> Tensor:
        """Position embedding resampled to the token grid: ``(1, h*w, C)``."""
        pos = self.vit.pos_embed
        skip = 0 if self.no_embed_class else self.prefix
        grid = pos[:, skip:].float().reshape(1, self.grid[0], self.grid[1], -1)
        wh = bicubic_aa_matrix(self.grid[0], h_like)
        ww = bicubic_aa_matrix(self.grid[1], w_like)
        out = torch.einsum("ij,bjlc,kl->bikc", wh, grid, ww)
        return out.reshape(1, -1, pos.shape[-1]).to(pos.dtype)

    def forward(self, rgb: Tensor) -> Tensor:
        """``(B,3,H,W) -> (B,C,H/p,W/p)``."""
        vit = self.vit
        x = vit.patch_embed.proj(rgb)  # (B,C,h,w)
        b, c = x.shape[0], x.shape[1]
        h_like = x[0, 0, :, 0]
        w_like = x[0, 0, 0, :]
        x = vit.patch_embed.norm(x.flatten(2).transpose(1, 2))
        pos = self._pos_grid(h_like, w_like)
        prefix = []
        if vit.cls_token is not None:
            prefix.append(vit.cls_token.expand(b, -1, -1))
        if getattr(vit, "reg_token", None) is not None:
            prefix.append(vit.reg_token.expand(b, -1, -1))
        if self.no_embed_class:
            x = torch.cat(prefix + [x + pos], dim=1)
        else:
            if self.prefix:
                pos = torch.cat([vit.pos_embed[:, : self.prefix], pos], dim=1)
            x = torch.cat(prefix + [x], dim=1) + pos
        x = vit.norm(vit.blocks(vit.norm_pre(x)))
        tokens = x[:, self.prefix :].transpose(1, 2)
        return tokens.reshape(b, c, h_like.shape[0], w_like.shape[0])


class PromptOnnxModel(nn.Module):
    """GeomPrompt / GeomPrompt-Recovery as an export-friendly module returning the prompt only.

    * GeomPrompt: ``rgb (B,3,H,W)`` ImageNet-normalised -> ``prompt (B,3,H,W)``.
    * Recovery: ``rgb``, ``depth (B,1,H,W)`` float on the 0..255 scale -> ``prompt``.

    H and W must be multiples of 16. Shares the module's weights.
    """

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        if getattr(module, "family", None) != "geomprompt":
            raise ValueError(f"expected a GeomPrompt module, got {type(module).__name__}")
        self.module = module
        self.encoder = TraceableViT(module.encoder)
        self.is_recovery = bool(module.is_recovery)

    def forward(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        """``(B,3,H,W)[, (B,1,H,W)] -> (B,3,H,W)``."""
        m = self.module
        x = rgb
        factor = m.scale_for(rgb.shape[-2:])  # as encode_rgb: the ViT sees the upscaled image
        if factor > 1:
            x = F.interpolate(rgb, scale_factor=factor, mode="bilinear", align_corners=False)
        tokens = self.encoder(x)
        if not self.is_recovery:
            delta = m.decoder(tokens)
            raw = (m.gray_mean + m.residual(delta, rgb.shape[-2:])).expand(-1, 3, -1, -1)
            return m.refine(raw)
        if depth is None:
            raise ValueError("GeomPrompt-Recovery needs depth (B,1,H,W) on the 0..255 scale")
        depth_raw = depth.expand(-1, 3, -1, -1)
        depth_norm = (depth_raw / 255.0 - m.depth_mean) / m.depth_std
        feats = m.depth_encoder(depth_norm)
        feats = F.interpolate(feats, size=tokens.shape[-2:], mode="bilinear", align_corners=False)
        delta = m.decoder(m.fuser(torch.cat([tokens, feats], dim=1)))
        raw = (depth_raw + m.residual(delta, rgb.shape[-2:])).clamp(0.0, 255.0)
        return m.refine(raw)


class _ExplicitBasesNMF(NMF2D):
    """NMF2D whose bases come from :attr:`bases` (a buffer, or a tensor set per call)."""

    def __init__(self, nmf: NMF2D, bases: Tensor) -> None:
        super().__init__(nmf.num_groups, nmf.rank, nmf.train_steps, nmf.eval_steps, nmf.inv_t)
        self.training = nmf.training
        self.register_buffer("fixed_bases", bases)
        self.override: Tensor | None = None

    def build_bases(self, batch: int, dim: int, device: torch.device, dtype: torch.dtype) -> Tensor:
        bases = self.override if self.override is not None else self.fixed_bases
        return bases.to(device=device, dtype=dtype).expand(batch * self.num_groups, -1, -1)


def seeded_bases(dim: int, rank: int, seed: int = 0) -> Tensor:
    """Deterministic NMF bases ``(1, dim, rank)``: uniform [0,1) from a seeded generator, L2
    normalised over ``dim`` (the distribution DFormer draws from)."""
    gen = torch.Generator().manual_seed(seed)
    return F.normalize(torch.rand((1, dim, rank), generator=gen), dim=1)


def _adaptive_pool_matrix(n_in_like: Tensor, n_out: int) -> Tensor:
    """Averaging matrix ``(n_out, n_in)`` of ``adaptive_avg_pool`` along one axis: row ``i``
    averages ``[floor(i*n/o), ceil((i+1)*n/o))``, ``n = n_in_like.numel()``."""
    j = torch.arange(n_in_like.shape[0], device=n_in_like.device)
    n = j.new_full((), 1) * n_in_like.shape[0]
    i = torch.arange(n_out, device=n_in_like.device)
    start = torch.div(i * n, n_out, rounding_mode="floor")
    end = torch.div((i + 1) * n + n_out - 1, n_out, rounding_mode="floor")
    mask = ((j[None, :] >= start[:, None]) & (j[None, :] < end[:, None])).float()
    return mask / mask.sum(dim=1, keepdim=True)


class TraceableOps(torch.overrides.TorchFunctionMode):
    """Re-expresses ops whose ONNX export needs static sizes with shape-symbolic equivalents.

    ``F.adaptive_avg_pool2d(x, (oh, ow))`` (DFormer's global branch pools to 7x7 from any size)
    becomes two averaging matrices built from ``x``'s traced shape.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is F.adaptive_avg_pool2d:
            x, size = args[0], args[1] if len(args) > 1 else kwargs["output_size"]
            oh, ow = (size, size) if isinstance(size, int) else size
            if oh is not None and ow is not None and x.ndim == 4:
                ph = _adaptive_pool_matrix(x[0, 0, :, 0], int(oh)).to(x.dtype)
                pw = _adaptive_pool_matrix(x[0, 0, 0, :], int(ow)).to(x.dtype)
                return torch.einsum("ij,bcjl,kl->bcik", ph, x, pw)
        return func(*args, **kwargs)


def _nmf_modules(module: nn.Module) -> list[tuple[nn.Module, str, NMF2D]]:
    found = []
    for parent in module.modules():
        for name, child in parent.named_children():
            if isinstance(child, NMF2D):
                found.append((parent, name, child))
    return found


class SegmentOnnxModel(nn.Module):
    """Prompt module + frozen segmenter as one export-friendly graph returning logits.

    * GeomPrompt: ``rgb (B,3,H,W)`` -> ``logits (B,K,H,W)``.
    * Recovery: ``rgb``, ``depth (B,1,H,W)`` on the 0..255 scale -> ``logits``.
    * No prompt module (the segmenter alone): ``rgb``, ``prompt (B,3,H,W)`` (normalised, as
      the prompt modules output it) -> ``logits``.
    * With ``nmf_bases="input"`` (DFormer): one more input ``nmf_bases (1,D,R)``.

    H and W must be multiples of 32. The segmenter is deep-copied (its NMF is replaced), the
    prompt module is shared.

    Args:
        prompt_module: a GeomPrompt or GeomPrompt-Recovery module, or None for the segmenter
            alone.
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        nmf_bases: ``"fixed"`` (seeded bases stored in the graph) or ``"input"``.
        seed: seed of the fixed bases.
    """

    def __init__(
        self,
        prompt_module: nn.Module,
        segmenter: nn.Module,
        nmf_bases: Literal["fixed", "input"] = "fixed",
        seed: int = 0,
    ) -> None:
        super().__init__()
        if nmf_bases not in ("fixed", "input"):
            raise ValueError(f"nmf_bases must be 'fixed' or 'input', got {nmf_bases!r}")
        self.prompt = PromptOnnxModel(prompt_module) if prompt_module is not None else None
        self.segmenter = copy.deepcopy(segmenter).eval()
        self.nmf: list[_ExplicitBasesNMF] = []
        for parent, name, nmf in _nmf_modules(self.segmenter):
            dim = parent.ham_in.conv.out_channels // nmf.num_groups
            explicit = _ExplicitBasesNMF(nmf, seeded_bases(dim, nmf.rank, seed))
            setattr(parent, name, explicit)
            self.nmf.append(explicit)
        self.bases_input = nmf_bases == "input" and bool(self.nmf)
        self.is_recovery = self.prompt is not None and self.prompt.is_recovery
        self.takes_prompt = self.prompt is None

    def input_names(self) -> list[str]:
        names = ["rgb"] + (["depth"] if self.is_recovery else [])
        names += ["prompt"] if self.takes_prompt else []
        return names + (["nmf_bases"] if self.bases_input else [])

    def forward(self, rgb: Tensor, *extra: Tensor) -> Tensor:
        """``(B,3,H,W)[, depth (B,1,H,W) | prompt (B,3,H,W)][, nmf_bases (1,D,R)] ->
        (B,K,H,W)``."""
        extra = list(extra)
        depth = extra.pop(0) if self.is_recovery else None
        given = extra.pop(0) if self.takes_prompt else None
        bases = extra.pop(0) if self.bases_input else None
        for nmf in self.nmf:
            nmf.override = bases
        try:
            prompt = given if self.prompt is None else self.prompt(rgb, depth)
            with TraceableOps():
                return self.segmenter(rgb, prompt=prompt)
        finally:
            for nmf in self.nmf:
                nmf.override = None


def _example_inputs(wrapper: nn.Module, hw: tuple[int, int], batch: int, seed: int) -> list[Tensor]:
    gen = torch.Generator().manual_seed(seed)
    h, w = hw
    inputs = [torch.randn((batch, 3, h, w), generator=gen)]
    if getattr(wrapper, "is_recovery", False):
        inputs.append(torch.rand((batch, 1, h, w), generator=gen) * 255.0)
    if getattr(wrapper, "takes_prompt", False):  # a normalised prompt, as the modules output it
        inputs.append(torch.randn((batch, 3, h, w), generator=gen))
    if getattr(wrapper, "bases_input", False):
        nmf = wrapper.nmf[0]
        inputs.append(seeded_bases(nmf.fixed_bases.shape[1], nmf.rank, seed + 1))
    return inputs


def _input_names(wrapper: nn.Module) -> list[str]:
    if isinstance(wrapper, SegmentOnnxModel):
        return wrapper.input_names()
    return ["rgb", "depth"] if wrapper.is_recovery else ["rgb"]


def export_onnx(
    wrapper: nn.Module,
    path: str | os.PathLike,
    example_hw: tuple[int, int] = (480, 640),
    opset: int = 17,
    dynamo: bool = False,
) -> Path:
    """Export a :class:`PromptOnnxModel` or :class:`SegmentOnnxModel` with dynamic B, H, W.

    Args:
        wrapper: the wrapper module (eval mode is set here).
        path: output ``.onnx`` file (written atomically).
        example_hw: the example input size used for tracing (multiples of 32).
        opset: ONNX opset.
        dynamo: use the ``torch.export``-based exporter instead of the TorchScript one.

    Returns:
        The written path.
    """
    from geomprompt.utils import atomic_write

    wrapper = wrapper.eval()
    inputs = tuple(_example_inputs(wrapper, example_hw, 1, 0))
    names = _input_names(wrapper)
    out_name = "logits" if isinstance(wrapper, SegmentOnnxModel) else "prompt"
    axes: dict[str, dict[int, str]] = {
        n: {0: "batch", 2: "height", 3: "width"} for n in names if n != "nmf_bases"
    }
    axes[out_name] = {0: "batch", 2: "height", 3: "width"}

    def write(tmp: Path) -> None:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # TracerWarnings about shape-dependent Python checks
            kwargs: dict[str, Any] = {"dynamo": dynamo, "opset_version": opset}
            if dynamo:
                dim = torch.export.Dim.DYNAMIC
                shapes = [{0: dim, 2: dim, 3: dim} if n != "nmf_bases" else None for n in names]
                kwargs["dynamic_shapes"] = tuple(shapes)
            else:
                kwargs["dynamic_axes"] = axes
            torch.onnx.export(
                wrapper,
                inputs,
                str(tmp),
                input_names=names,
                output_names=[out_name],
                **kwargs,
            )

    return atomic_write(Path(path).with_suffix(".onnx"), write)


def onnx_session(path: str | os.PathLike, threads: int | None = None):
    """An onnxruntime CPU session for ``path`` (all graph optimisations on)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads is not None:
        opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def verify_onnx(
    path: str | os.PathLike,
    wrapper: nn.Module,
    sizes: list[tuple[int, int]],
    batch: int = 1,
    atol: float = ATOL,
    rtol: float = RTOL,
    seed: int = 0,
) -> dict[str, Any]:
    """Run the graph in onnxruntime and the wrapper in eager on the same random inputs.

    Passes when, for every size, ``max|onnx - eager| <= atol + rtol * max|eager|``. For logits
    the argmax agreement is reported too.

    Returns:
        ``{"passed", "atol", "rtol", "checks": [{"hw", "max_abs_diff", "bound", ...}]}``.
    """
    from geomprompt.export.runner import GraphRunner

    runner = GraphRunner(path, "onnxruntime")
    checks = []
    for k, hw in enumerate(sizes):
        inputs = _example_inputs(wrapper, hw, batch, seed + 17 * k + 1)
        with torch.no_grad():
            ref = wrapper.eval()(*inputs).float().numpy()
        out = runner.run({n: t.numpy() for n, t in zip(runner.input_names, inputs)})
        if out.shape != ref.shape:
            raise ValueError(f"{path}: onnx output {out.shape} but eager {ref.shape} at {hw}")
        diff = float(np.abs(out - ref).max())
        bound = atol + rtol * float(np.abs(ref).max())
        check = {"hw": list(hw), "max_abs_diff": diff, "bound": bound, "ok": diff <= bound}
        if isinstance(wrapper, SegmentOnnxModel):
            check["argmax_agreement"] = float((out.argmax(1) == ref.argmax(1)).mean())
        checks.append(check)
    return {
        "passed": all(c["ok"] for c in checks),
        "atol": atol,
        "rtol": rtol,
        "rule": "max|onnx - eager| <= atol + rtol * max|eager|",
        "checks": checks,
    }


def nmf_bases_spread(wrapper: SegmentOnnxModel, hw: tuple[int, int], draws: int = 3) -> dict:
    """How much DFormer's own per-call random bases move the logits (eager, official redraw) at
    ``hw``, to set the fixed-bases graph in context: ``{"max_abs_diff", "argmax_agreement"}``
    between the fixed-bases output and ``draws`` fresh draws."""
    if not wrapper.nmf:
        return {"max_abs_diff": 0.0, "argmax_agreement": 1.0}
    inputs = _example_inputs(wrapper, hw, 1, 123)
    with torch.no_grad():
        ref = wrapper(*inputs)
        diffs, agree = [], []
        saved = [nmf.fixed_bases for nmf in wrapper.nmf]
        try:
            for d in range(draws):
                for nmf in wrapper.nmf:
                    dim = nmf.fixed_bases.shape[1]
                    nmf.fixed_bases = seeded_bases(dim, nmf.rank, 1000 + d)
                out = wrapper(*inputs)
                diffs.append(float((out - ref).abs().max()))
                agree.append(float((out.argmax(1) == ref.argmax(1)).float().mean()))
        finally:
            for nmf, bases in zip(wrapper.nmf, saved):
                nmf.fixed_bases = bases
    return {"max_abs_diff": max(diffs), "argmax_agreement": min(agree)}
