"""Inference on a user's images: RGB (and optionally depth) in, segmentation out.

Runs the method of "GeomPrompt" (authors' code kja7/geomprompt, MIT licence) with a frozen
DFormer (VCIP-RGBD/DFormer, MIT) or GeminiFusion (JiaDingCN/GeminiFusion, MIT) segmenter:

* no depth: GeomPrompt predicts the prompt from RGB;
* depth: GeomPrompt-Recovery repairs it (or, with ``trust_depth=True``, the depth is fed as is).

Images are ImageNet-normalised, zero-padded (in normalised space, as in training) to a multiple
of 32 (:func:`geomprompt.data.transforms.pad_to_multiple`), and the logits cropped back to the
image size. A given depth is decoded as the dataset decodes it
(:func:`geomprompt.data.dataset.decode_depth`), so predict sees the depth evaluation sees.
DFormer draws random NMF bases on every forward; the pipeline seeds them per call with
``runtime.eval_seed(seed)`` (``12345 + seed``, evaluation's seed of its first image), so the same
image gives the same labels, and the labels of evaluation and of the ONNX graph.

    from geomprompt.predict import Pipeline

    pipe = Pipeline.from_checkpoints(segmenter="dformer_base",
                                     segmenter_checkpoint="SUNRGBD_DFormer_Base.pth",
                                     prompt_checkpoint="runs/geomprompt")
    result = pipe(rgb_uint8)            # result.labels (H,W), result.prompt (H,W) uint8
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from geomprompt import runtime
from geomprompt.data.dataset import decode_depth
from geomprompt.data.transforms import normalize_rgb, pad_to_multiple
from geomprompt.models.depth_space import normalise_depth, prompt_to_depth

__all__ = ["Pipeline", "PipelineResult", "colour_overlay", "palette", "save_result"]

#: Smallest image side accepted (GeminiFusion needs 29 px, DFormer's last stage 1/32).
MIN_SIDE = 32


@dataclass
class PipelineResult:
    """What one call of :class:`Pipeline` returns.

    Attributes:
        labels: ``(H,W)`` int64 class indices (0-based, into ``class_names``).
        logits: ``(K,H,W)`` float32 logits at the image size (CPU).
        prompt: ``(H,W)`` uint8, the depth-like input the segmenter saw (0..255, near = 0).
        depth_source: ``"geomprompt"``, ``"recovery"`` or ``"depth"``.
        class_names: names of the ``K`` classes.
        timings_ms: ``{"prompt", "segmenter", "total"}``.
        warnings: problems that were handled (e.g. a depth map resized to the image).
        route: with ``route=`` set, the route taken: ``sensor``, ``recovery`` or ``geomprompt``.
        health: with ``route=`` set, the depth's health and each route's expected mIoU
            (:meth:`geomprompt.routing.router.RouteDecision.to_dict`).
    """

    labels: np.ndarray
    logits: Tensor
    prompt: np.ndarray
    depth_source: str
    class_names: list[str]
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    route: str | None = None
    health: dict[str, Any] | None = None

    @property
    def probabilities(self) -> Tensor:
        """Softmax over classes, ``(K,H,W)``."""
        return self.logits.softmax(dim=0)

    def summary(self) -> dict[str, Any]:
        """JSON-ready description: size, depth source, class pixel fractions, timings."""
        counts = np.bincount(self.labels.ravel(), minlength=len(self.class_names))
        total = max(1, int(counts.sum()))
        present = {
            self.class_names[k]: round(int(c) / total, 6)
            for k, c in sorted(enumerate(counts), key=lambda kc: -kc[1])
            if c > 0
        }
        return {
            "height": int(self.labels.shape[0]),
            "width": int(self.labels.shape[1]),
            "depth_source": self.depth_source,
            "class_pixel_fractions": present,
            "prompt_mean": float(self.prompt.mean()),
            "prompt_std": float(self.prompt.std()),
            "timings_ms": self.timings_ms,
            "warnings": self.warnings,
            **({"route": self.route, "routing": self.health} if self.route is not None else {}),
        }


def _default_class_names(k: int) -> list[str]:
    from geomprompt.data.classes import NYUV2_CLASSES, SUNRGBD_CLASSES

    if k == len(SUNRGBD_CLASSES):
        return list(SUNRGBD_CLASSES)
    if k == len(NYUV2_CLASSES):
        return list(NYUV2_CLASSES)
    return [f"class{i}" for i in range(k)]


def _config_of(path: str | os.PathLike | None) -> dict[str, Any]:
    from geomprompt.models.io import is_geomprompt_checkpoint, read_config

    if path is None or not is_geomprompt_checkpoint(path):
        return {}
    return read_config(path)


class Pipeline:
    """Frozen segmenter + prompt modules behind ``pipeline(rgb, depth=None)``.

    Args:
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        prompt: a GeomPrompt module (used when no depth is given), or None.
        recovery: a GeomPrompt-Recovery module (used when depth is given), or None.
        class_names: names of the segmenter's classes (default: SUN RGB-D / NYUv2 by count).
        device: ``auto``/``None`` (a GPU when there is one), ``cpu``, ``cuda`` or ``cuda:N``.
        trust_depth: feed a given depth directly instead of repairing it.
        strict: raise instead of resizing a depth map whose size differs from the image.
        seed: DFormer's per-call NMF bases are drawn after ``torch.manual_seed(12345 + seed)``
            (:func:`geomprompt.runtime.eval_seed`), as evaluation draws them for its first image
            and as ``geomprompt export --seed`` fixes them in the graph.
        precision: ``auto`` (float16 autocast on CUDA, fp32 on a CPU), ``fp32``, ``bf16`` or
            ``fp16`` autocast of the prompt module and the segmenter.
        route: ``None`` (the route follows from the arguments: GeomPrompt without depth,
            Recovery or ``trust_depth`` with it); ``"auto"``: judge each frame's depth and route
            it (:mod:`geomprompt.routing`); ``"sensor"``, ``"recovery"``, ``"geomprompt"``:
            that route for every frame. With a route, results carry ``route`` and ``health``.
        router: ``route="auto"``: a :class:`~geomprompt.routing.router.Router` or the folder /
            ``router.json`` written by ``geomprompt fit-router`` (``None``: the default rules).
        backend: ``torch``, or ``onnxruntime`` / ``openvino`` (CPU): the prompt modules and
            the segmenter run as graphs exported when the pipeline is built
            (:mod:`geomprompt.export.backends`; same labels as ``torch``); OpenVINO runs
            ``precision`` fp32 or bf16 (where the CPU has it).
        prompt_graph: a graph file to run as GeomPrompt instead of the exported module (e.g.
            the INT8 IR of ``geomprompt export --format openvino --quantize int8``).
    """

    def __init__(
        self,
        segmenter: torch.nn.Module,
        prompt: torch.nn.Module | None = None,
        recovery: torch.nn.Module | None = None,
        class_names: list[str] | None = None,
        device: str | torch.device | None = None,
        trust_depth: bool = False,
        strict: bool = False,
        seed: int = 0,
        precision: str = "auto",
        route: str | None = None,
        router: Any = None,
        backend: str = "torch",
        prompt_graph: str | os.PathLike | None = None,
    ) -> None:
        from geomprompt.routing.inference import check_route

        check_route(route, prompt is not None, recovery is not None)
        self.device = runtime.resolve_device(device)
        self.precision = runtime.resolve_precision(precision, self.device)
        self.segmenter = segmenter.to(self.device).eval()
        self.prompt = prompt.to(self.device).eval() if prompt is not None else None
        self.recovery = recovery.to(self.device).eval() if recovery is not None else None
        k = int(segmenter.num_classes)
        names = list(class_names) if class_names else _default_class_names(k)
        if len(names) != k:
            warnings.warn(
                f"{len(names)} class names for a {k}-class segmenter; using generic names",
                stacklevel=2,
            )
            names = [f"class{i}" for i in range(k)]
        self.class_names = names
        self.trust_depth = trust_depth
        self.strict = strict
        self.seed = int(seed)
        self.route = route
        self.router = None
        if route is not None:
            from geomprompt.routing.router import load_router

            self.router = load_router(router)
        self.info: dict[str, Any] = {}
        self._init_backend(backend, prompt_graph)

    @classmethod
    def from_checkpoints(
        cls,
        segmenter: str,
        segmenter_checkpoint: str | os.PathLike,
        prompt_checkpoint: str | os.PathLike | torch.nn.Module | None = None,
        recovery_checkpoint: str | os.PathLike | torch.nn.Module | None = None,
        device: str | torch.device | None = None,
        seed: int = 0,
        precision: str = "auto",
        **kwargs: Any,
    ) -> Pipeline:
        """Build from checkpoint files (official segmenter ``.pth`` or ours; our prompt folders /
        run folders), loaded by :func:`geomprompt.models.io.load_prompt_checkpoint`.

        ``prompt_checkpoint`` must hold a GeomPrompt module and ``recovery_checkpoint`` a
        GeomPrompt-Recovery one, both trained for ``segmenter``. ``kwargs`` go to the
        constructor (``trust_depth``, ``strict``, ``class_names``).
        """
        from geomprompt.models.io import load_prompt_checkpoint
        from geomprompt.models.official import load_segmenter
        from geomprompt.models.segmenter import FrozenSegmenter

        if not Path(segmenter_checkpoint).exists():
            raise FileNotFoundError(
                f"--segmenter-checkpoint {segmenter_checkpoint} does not exist (an official "
                "DFormer/GeminiFusion file, one of our checkpoints, or a run folder)"
            )
        loaded = {}
        for method, path in (("geomprompt", prompt_checkpoint), ("recovery", recovery_checkpoint)):
            if path is not None:
                loaded[method] = load_prompt_checkpoint(path, method, segmenter)
        seg = FrozenSegmenter(load_segmenter(segmenter, segmenter_checkpoint))
        configs = [c.config for c in loaded.values()] + [_config_of(segmenter_checkpoint)]
        names = next((c["class_names"] for c in configs if c.get("class_names")), None)
        if names is not None and len(names) != seg.num_classes:
            raise ValueError(
                f"the prompt checkpoint lists {len(names)} classes but {segmenter_checkpoint} "
                f"predicts {seg.num_classes}: they were not trained together"
            )
        kwargs.setdefault("class_names", names)
        prompt = loaded["geomprompt"].module if "geomprompt" in loaded else None
        recovery = loaded["recovery"].module if "recovery" in loaded else None
        pipe = cls(seg, prompt, recovery, device=device, seed=seed, precision=precision, **kwargs)

        def where(path) -> str | None:
            return None if path is None or isinstance(path, torch.nn.Module) else str(path)

        pipe.info = {
            "segmenter": segmenter,
            "segmenter_checkpoint": str(segmenter_checkpoint),
            "prompt_checkpoint": where(prompt_checkpoint),
            "recovery_checkpoint": where(recovery_checkpoint),
            "device": str(pipe.device),
            "precision": pipe.precision,
            "seed": pipe.seed,
            "backend": pipe.backend,
        }
        if pipe.route is not None:
            router = kwargs.get("router")
            pipe.info["route"] = pipe.route
            pipe.info["router"] = (
                str(router) if isinstance(router, (str, os.PathLike)) else
                "default rules" if router is None else "a Router object"
            )  # fmt: skip
        return pipe

    # ------------------------------------------------------------------------------ inputs
    @staticmethod
    def _check_rgb(rgb: np.ndarray) -> None:
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
            shape = getattr(rgb, "shape", None)
            raise ValueError(f"rgb must be an (H,W,3) uint8 array in RGB order, got shape {shape}")
        if rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8 (0..255), got {rgb.dtype}")
        if min(rgb.shape[:2]) < MIN_SIDE:
            raise ValueError(
                f"image {rgb.shape[0]}x{rgb.shape[1]} (HxW) is too small: both sides must be at "
                f"least {MIN_SIDE} pixels for the segmenters; upscale it first"
            )

    def _depth_u8(self, depth: np.ndarray, hw: tuple[int, int], notes: list[str]) -> np.ndarray:
        """Any depth array -> ``(H,W)`` uint8 sized like the image: decoded as the dataset
        decodes depth (:func:`~geomprompt.data.dataset.decode_depth`), then resized
        (nearest-neighbour, with a warning) when its size differs, unless ``strict``."""
        import cv2

        d = decode_depth(depth, "depth")
        if d.shape != hw:
            msg = f"depth {d.shape[0]}x{d.shape[1]} differs from the image {hw[0]}x{hw[1]} (HxW)"
            if self.strict:
                raise ValueError(msg + " (--strict): resize the depth to the image first")
            d = cv2.resize(d, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
            notes.append(msg + "; resized with nearest-neighbour")
            warnings.warn(notes[-1], stacklevel=4)
        return d

    def _to_tensor(self, rgb: np.ndarray) -> Tensor:
        """``(H,W,3)`` uint8 -> ``(1,3,H,W)`` ImageNet-normalised, as the data transforms do."""
        return normalize_rgb(rgb)[None].to(self.device)

    # ---------------------------------------------------------------------------- backends
    def _init_backend(self, backend: str, prompt_graph: str | os.PathLike | None) -> None:
        """Graphs of the prompt modules and the segmenter for a non-torch ``backend``."""
        from geomprompt.export.backends import GraphRunner, check_backend

        check_backend(backend, self.device, self.precision)
        self.backend = backend
        self._graphs: dict[str, GraphRunner] = {}
        if backend == "torch":
            if prompt_graph is not None:
                raise ValueError(
                    "prompt_graph (--prompt-graph) needs --backend onnxruntime or openvino"
                )
            return
        from geomprompt.export.onnx import PromptOnnxModel, SegmentOnnxModel

        precision = "fp32" if self.precision == "auto" else self.precision
        seg = SegmentOnnxModel(None, self.segmenter, seed=runtime.eval_seed(self.seed))
        self._graphs["segmenter"] = GraphRunner(seg, backend, precision)
        if self.prompt is not None or prompt_graph is not None:
            wrapper = None if prompt_graph is not None else PromptOnnxModel(self.prompt)
            self._graphs["prompt"] = GraphRunner(wrapper, backend, precision, prompt_graph)
        if self.recovery is not None:
            self._graphs["recovery"] = GraphRunner(
                PromptOnnxModel(self.recovery), backend, precision
            )

    def _run_prompt(self, x: Tensor) -> Tensor:
        """``(1,3,H,W) -> (1,3,H,W)`` GeomPrompt's prompt."""
        graph = self._graphs.get("prompt")
        return graph(x) if graph is not None else self.prompt(x)[0]

    def _run_recovery(self, x: Tensor, d: Tensor) -> Tensor:
        """``(1,3,H,W), (1,1,H,W) 0..255 -> (1,3,H,W)`` Recovery's prompt."""
        graph = self._graphs.get("recovery")
        return graph(x, d) if graph is not None else self.recovery.forward_u8(x, d)[0]

    def _run_segmenter(self, x: Tensor, prompt: Tensor) -> Tensor:
        """``(1,3,H,W), (1,3,H,W) -> (1,K,H,W)`` logits (NMF bases seeded by the caller)."""
        graph = self._graphs.get("segmenter")
        return graph(x, prompt) if graph is not None else self.segmenter(x, prompt=prompt)

    # ------------------------------------------------------------------------------- call
    def reset_sequence(self) -> None:
        """Start a new video: forget the routing hysteresis of the previous one."""
        if self.router is not None:
            self.router.reset()

    @torch.inference_mode()
    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray | None = None, sequence: bool = False
    ) -> PipelineResult:
        """Segment one image.

        Args:
            rgb: ``(H,W,3)`` uint8, RGB order.
            depth: optional depth as stored (near = 0): ``(H,W)`` uint8, 16-bit (``/256``) or
                float on the 8-bit scale, or grey stored as ``(H,W,C)``; decoded by
                :func:`~geomprompt.data.dataset.decode_depth` and resized to the image with a
                warning unless ``strict``. With ``route="auto"`` anything may come (NaN,
                all zero, another size, ...): it is judged, never refused.
            sequence: the frame continues a video (``route="auto"``: hysteresis; call
                :meth:`reset_sequence` before a new video).
        """
        self._check_rgb(rgb)
        notes: list[str] = []
        h, w = rgb.shape[:2]
        trust, decision = self.trust_depth, None
        if self.route is not None:
            from geomprompt.routing.inference import route_frame

            decision = route_frame(self, depth, (h, w), sequence)
            trust = decision.route == "sensor"
            depth = None if decision.route == "geomprompt" else decision.depth_u8
        x = pad_to_multiple(self._to_tensor(rgb), 32, value=0.0)
        d = None
        if depth is not None:
            du8 = self._depth_u8(depth, (h, w), notes)
            d = torch.from_numpy(du8.astype(np.float32))[None, None].to(self.device)
            d = pad_to_multiple(d, 32, value=0.0)
        if d is None and self.prompt is None:
            raise ValueError(
                "no depth was given and no GeomPrompt checkpoint is loaded: pass "
                "--prompt-checkpoint, or --depth (with --recovery-checkpoint or --trust-depth)"
            )
        if d is not None and not trust and self.recovery is None:
            raise ValueError(
                "a depth map was given but no GeomPrompt-Recovery checkpoint is loaded: pass "
                "--recovery-checkpoint to repair it, or --trust-depth to use it as it is"
            )
        fork = [self.device] if self.device.type == "cuda" else []
        with runtime.autocast(self.device, self.precision):
            t0 = time.perf_counter()
            if d is None:
                source, prompt = "geomprompt", self._run_prompt(x)
            elif trust:
                prompt = normalise_depth(d)
                source = "depth"
            else:
                source, prompt = "recovery", self._run_recovery(x, d)
            t1 = time.perf_counter()
            with torch.random.fork_rng(devices=fork):
                torch.manual_seed(runtime.eval_seed(self.seed))
                logits = self._run_segmenter(x, prompt)
        logits = logits[0, :, :h, :w].float().cpu()
        t2 = time.perf_counter()
        grey = prompt_to_depth(prompt[0, 0, :h, :w].float()).clamp(0, 255)
        return PipelineResult(
            labels=logits.argmax(0).numpy(),
            logits=logits,
            prompt=grey.round().to(torch.uint8).cpu().numpy(),
            depth_source=source,
            class_names=self.class_names,
            timings_ms={
                "prompt": (t1 - t0) * 1e3,
                "segmenter": (t2 - t1) * 1e3,
                "total": (t2 - t0) * 1e3,
                **({"health": decision.health.ms} if decision is not None else {}),
            },
            warnings=notes,
            route=None if decision is None else decision.route,
            health=None if decision is None else decision.to_dict(),
        )


# --------------------------------------------------------------------------------- outputs
def palette(k: int) -> np.ndarray:
    """``(k,3)`` uint8 distinct colours (golden-angle hues, fixed per class index)."""
    import cv2

    hues = (np.arange(k) * 137.508) % 180
    hsv = np.stack([hues, np.full(k, 200), 255 - 60 * (np.arange(k) % 3)], axis=1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def colour_overlay(
    rgb: np.ndarray, labels: np.ndarray, class_names: list[str], alpha: float = 0.5
) -> np.ndarray:
    """The image blended with class colours, plus a legend of the classes present (most
    pixels first) on a panel at the right: ``(H,W,3) -> (H,W+panel,3)`` uint8 RGB."""
    import cv2

    colours = palette(len(class_names))
    blend = (rgb.astype(np.float32) * (1 - alpha) + colours[labels] * alpha).astype(np.uint8)
    counts = np.bincount(labels.ravel(), minlength=len(class_names))
    present = [k for k in np.argsort(-counts) if counts[k] > 0]
    row = 18
    rows = max(1, min(len(present), (rgb.shape[0] - 4) // row))
    panel = np.full((rgb.shape[0], 170, 3), 255, np.uint8)
    for i, k in enumerate(present[:rows]):
        y = 4 + i * row
        panel[y : y + 12, 6:22] = colours[k]
        text = f"{class_names[k][:16]} {100 * counts[k] / labels.size:.0f}%"
        cv2.putText(panel, text, (28, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return np.concatenate([blend, panel], axis=1)


def save_result(
    result: PipelineResult,
    rgb: np.ndarray,
    out_dir: str | os.PathLike,
    stem: str,
    extra: dict[str, Any] | None = None,
    write_json: bool = True,
) -> dict[str, str]:
    """Write ``<stem>_labels.png`` (value = class index + 1, the dataset convention; 0 is never
    written), ``<stem>_overlay.png``, ``<stem>_prompt.png`` and ``<stem>.json`` to ``out_dir``.

    Returns:
        ``{"labels", "overlay", "prompt"[, "summary"]}`` paths.
    """
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "labels": out / f"{stem}_labels.png",
        "overlay": out / f"{stem}_overlay.png",
        "prompt": out / f"{stem}_prompt.png",
    }
    if len(result.class_names) > 254:
        raise ValueError("label PNGs hold at most 254 classes")
    Image.fromarray((result.labels + 1).astype(np.uint8)).save(paths["labels"])
    overlay = colour_overlay(rgb, result.labels, result.class_names)
    if result.route is not None:
        from geomprompt.routing.overlay import route_banner

        overlay = route_banner(overlay, result.route, (result.health or {}).get("health"))
    Image.fromarray(overlay).save(paths["overlay"])
    Image.fromarray(result.prompt).save(paths["prompt"])
    if write_json:
        from geomprompt.utils import write_json as dump

        summary = {
            **(extra or {}),
            **result.summary(),
            "class_names": result.class_names,
            "label_png": "value k = class k-1 (class_names index + 1); SUN RGB-D convention",
            "files": {k: v.name for k, v in paths.items()},
        }
        paths["summary"] = dump(out / f"{stem}.json", json.loads(json.dumps(summary)))
    return {k: str(v) for k, v in paths.items()}
