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
``runtime.eval_seed(seed)`` (evaluation's seed of its first image), so the same image gives the
same labels, and the labels of evaluation and of the ONNX graph.

    from geomprompt.predict import Pipeline

    pipe = Pipeline.from_checkpoints(segmenter="dformer_base",
                                     segmenter_checkpoint="SUNRGBD_DFormer_Base.pth",
                                     prompt_checkpoint="runs/geomprompt")
    result = pipe(rgb_uint8)            # result.labels (H,W), result.prompt (H,W) uint8

The result is a :class:`~geomprompt.predict.result.PipelineResult`; overlays are drawn by
:mod:`geomprompt.predict.overlay` and files written by :mod:`geomprompt.predict.saving`.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch import Tensor

from geomprompt import runtime
from geomprompt.data.dataset import decode_depth
from geomprompt.data.transforms import normalize_rgb, pad_to_multiple
from geomprompt.models.depth_space import normalise_depth, prompt_to_depth
from geomprompt.predict.overlay import colour_overlay, palette
from geomprompt.predict.result import PipelineResult, default_class_names
from geomprompt.predict.saving import save_result
from geomprompt.routing.inference import route_prompt

__all__ = ["Pipeline", "PipelineResult", "colour_overlay", "palette", "save_result"]

#: Smallest image side accepted (GeminiFusion needs 29 px, DFormer's last stage 1/32).
MIN_SIDE = 32


#: The farthest a depth sensor measures, in metres: float depth whose valid values all stay
#: below this, with fractions, is read as metres rather than the 8-bit scale (0..255).
_METRES_AT_MOST = 20.0


def _check_not_metres(depth: Any) -> None:
    """Float depth that reads as metres (no value above :data:`_METRES_AT_MOST`): a
    ``ValueError`` when some values are fractional, a warning when all are whole numbers;
    ``Pipeline(rgb, depth)`` takes the 8-bit scale, metres go in as ``depth_m``."""
    if depth is None or not isinstance(depth, np.ndarray) or depth.dtype.kind != "f":
        return
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if not valid.size or valid.max() > _METRES_AT_MOST:
        return
    seen = f"depth is float with values {valid.min():.3g}..{valid.max():.3g}"
    if (valid != np.round(valid)).any():
        raise ValueError(
            f"{seen}, which reads as metres, but depth= is on the 8-bit scale (0..255, near = 0): "
            "pass metric depth as pipe(rgb, depth_m=metres), or pipe.encode_depth(metres) as "
            "depth="
        )
    warnings.warn(
        f"{seen}, read on the 8-bit scale (0..255), where it is nearly black: for depth in "
        "metres pass depth_m=... instead of depth=...",
        stacklevel=3,
    )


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
        seed: DFormer's per-call NMF bases are drawn after ``torch.manual_seed(eval_seed(seed))``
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
            (:mod:`geomprompt.predict.graphs`; same labels as ``torch``); OpenVINO runs
            ``precision`` fp32 or bf16 (where the CPU has it).
        prompt_graph: a graph file to run as GeomPrompt instead of the exported module (e.g.
            the INT8 IR of ``geomprompt export --format openvino --quantize int8``).
        depth_encoding: how metric depth becomes the segmenter's depth
            (:mod:`geomprompt.depth_encoding`, used by :meth:`encode_depth` and
            :meth:`run_recording`); ``None``: ``minmax8``, or what the segmenter checkpoint
            records (:meth:`from_checkpoints`).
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
        depth_encoding: str | None = None,
    ) -> None:
        from geomprompt.depth_encoding import DEFAULT_ENCODING, check_encoding
        from geomprompt.predict.graphs import build_graphs
        from geomprompt.routing.inference import check_route

        check_route(route, prompt is not None, recovery is not None)
        self.device = runtime.resolve_device(device)
        self.precision = runtime.resolve_precision(precision, self.device)
        self.segmenter = segmenter.to(self.device).eval()
        self.prompt = prompt.to(self.device).eval() if prompt is not None else None
        self.recovery = recovery.to(self.device).eval() if recovery is not None else None
        self.class_names = _class_names(class_names, int(segmenter.num_classes))
        self.trust_depth = trust_depth
        self.strict = strict
        self.seed = int(seed)
        self.route = route
        self.router = None
        if route is not None:
            from geomprompt.routing.router import load_router

            self.router = load_router(router)
        self.info: dict[str, Any] = {}
        modules = {"segmenter": self.segmenter, "prompt": self.prompt, "recovery": self.recovery}
        self._graphs = build_graphs(
            backend, self.device, self.precision, modules, self.seed, prompt_graph
        )
        self.backend = backend
        self.depth_encoding = check_encoding(depth_encoding or DEFAULT_ENCODING)

    @classmethod
    def from_checkpoints(
        cls,
        segmenter: str | None = None,
        segmenter_checkpoint: str | os.PathLike | None = None,
        prompt_checkpoint: str | os.PathLike | torch.nn.Module | None = None,
        recovery_checkpoint: str | os.PathLike | torch.nn.Module | None = None,
        device: str | torch.device | None = None,
        seed: int = 0,
        precision: str = "auto",
        **kwargs: Any,
    ) -> Pipeline:
        """Build from checkpoint files (official segmenter ``.pth`` or ours; our prompt folders /
        run folders), loaded by :func:`geomprompt.models.io.load_prompt`.

        ``segmenter`` is the registered name (``None``: read from one of our checkpoints; an
        official file needs it). ``prompt_checkpoint`` must hold a GeomPrompt module and
        ``recovery_checkpoint`` a GeomPrompt-Recovery one, both trained for ``segmenter``.
        ``kwargs`` go to the constructor (``trust_depth``, ``strict``, ``class_names``,
        ``route``, ``backend``, ``depth_encoding``, ...); ``depth_encoding`` defaults to the one
        the segmenter checkpoint records (:func:`geomprompt.models.io.depth_encoding`), else
        ``minmax8``.
        """
        from geomprompt.models.io import depth_encoding, segmenter_name
        from geomprompt.predict.loading import describe, load_modules

        if segmenter_checkpoint is None:
            raise ValueError(
                "segmenter_checkpoint is required: an official DFormer/GeminiFusion file, one of "
                "our checkpoints or a train-segmenter run folder"
            )
        segmenter = segmenter_name(segmenter, segmenter_checkpoint)

        seg, prompt, recovery, names = load_modules(
            segmenter, segmenter_checkpoint, prompt_checkpoint, recovery_checkpoint
        )
        kwargs.setdefault("class_names", names)
        if kwargs.get("depth_encoding") is None:
            kwargs["depth_encoding"] = depth_encoding(segmenter_checkpoint)
        pipe = cls(seg, prompt, recovery, device=device, seed=seed, precision=precision, **kwargs)
        pipe.info = describe(
            pipe, segmenter, segmenter_checkpoint, prompt_checkpoint, recovery_checkpoint,
            kwargs.get("router"),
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
        _check_large(rgb.shape[0], rgb.shape[1])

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

    def _inputs(self, rgb: np.ndarray, depth_u8: np.ndarray | None) -> tuple[Tensor, Tensor | None]:
        """``(H,W,3)`` uint8 and ``(H,W)`` uint8 -> ``(1,3,H',W')`` ImageNet-normalised and
        ``(1,1,H',W')`` float 0..255, zero-padded to a multiple of 32, on the device."""
        x = pad_to_multiple(normalize_rgb(rgb)[None].to(self.device), 32, value=0.0)
        if depth_u8 is None:
            return x, None
        d = torch.from_numpy(depth_u8.astype(np.float32))[None, None].to(self.device)
        return x, pad_to_multiple(d, 32, value=0.0)

    def _check_modules(self, d: Tensor | None, trust: bool) -> None:
        """The module this frame's route needs is loaded, or an error naming the flag."""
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

    def _metric_input(self, depth: np.ndarray | None, depth_m: np.ndarray) -> np.ndarray:
        """``depth_m`` (float metres) encoded for the segmenter; a ``ValueError`` when ``depth``
        is given too or ``depth_m`` is not float."""
        from geomprompt.depth_encoding import metric_depth

        if depth is not None:
            raise ValueError("give depth (as stored, near = 0) or depth_m (metres), not both")
        d = np.asarray(depth_m)
        if not np.issubdtype(d.dtype, np.floating):
            raise ValueError(
                f"depth_m must be float metres, got {d.dtype}: millimetres go in as "
                "depth_m=mm / 1000, a depth file through gp.read_depth_m(path, depth_format)"
            )
        return self.encode_depth(metric_depth(d, 1.0))

    def encode_depth(self, metres: np.ndarray) -> np.ndarray:
        """Metric ``(H,W)`` depth (metres, NaN holes) -> the ``(H,W)`` uint8 depth this
        pipeline's segmenter was trained on (:attr:`depth_encoding`)."""
        from geomprompt.depth_encoding import encode_depth

        return encode_depth(metres, self.depth_encoding)

    def run_recording(self, path: str | os.PathLike, options: Any = None) -> Iterator[Any]:
        """Segment every paired frame of a robot recording (``.bag``, ``.mcap``, ROS 2 bag).

        Args:
            path: the recording.
            options: a :class:`~geomprompt.recordings.RecordingOptions` (topics, ``max_dt``,
                ``depth_scale``, ``every``, ``max_frames``), or ``None``.

        Yields:
            ``(frame, result, record)``: the :class:`~geomprompt.recordings.RecordedFrame`,
            its :class:`PipelineResult` and the JSON-ready route record
            (:func:`geomprompt.predict.recording.route_record`). Frames without paired depth
            get GeomPrompt (or, with ``route="auto"``, the router's answer to missing depth).
        """
        from geomprompt.predict.recording import run_recording
        from geomprompt.recordings import RecordingReader

        return run_recording(self, RecordingReader(path, options))

    # ---------------------------------------------------------------------------- forward
    def _run_prompt(self, x: Tensor) -> Tensor:
        """``(1,3,H,W) -> (1,3,H,W)`` GeomPrompt's prompt."""
        graph = self._graphs.get("prompt")
        if graph is not None:
            return graph(x)
        return route_prompt("geomprompt", x, None, prompt=self.prompt).prompt

    def _run_recovery(self, x: Tensor, d: Tensor) -> Tensor:
        """``(1,3,H,W), (1,1,H,W) 0..255 -> (1,3,H,W)`` Recovery's prompt."""
        graph = self._graphs.get("recovery")
        if graph is not None:
            return graph(x, d)
        return route_prompt("recovery", x, d, recovery=self.recovery).prompt

    def _run_segmenter(self, x: Tensor, prompt: Tensor) -> Tensor:
        """``(1,3,H,W), (1,3,H,W) -> (1,K,H,W)`` logits (NMF bases seeded by the caller)."""
        graph = self._graphs.get("segmenter")
        return graph(x, prompt) if graph is not None else self.segmenter(x, prompt=prompt)

    def _forward(
        self, x: Tensor, d: Tensor | None, trust: bool
    ) -> tuple[str, Tensor, Tensor, float]:
        """One frame's route, then the segmenter: GeomPrompt without depth, the depth itself
        with ``trust``, else Recovery.

        Args:
            x: ``(1,3,H,W)`` ImageNet-normalised RGB.
            d: ``(1,1,H,W)`` float depth on the 8-bit scale (near = 0), or ``None``.
            trust: feed ``d`` as it is.

        Returns:
            ``(source, prompt (1,3,H,W), logits (1,K,H,W), prompt seconds)``; ``source`` is
            ``geomprompt``, ``depth`` or ``recovery``.
        """
        fork = [self.device] if self.device.type == "cuda" else []
        with runtime.autocast(self.device, self.precision):
            t0 = time.perf_counter()
            if d is None:
                source, prompt = "geomprompt", self._run_prompt(x)
            elif trust:
                source, prompt = "depth", normalise_depth(d)
            else:
                source, prompt = "recovery", self._run_recovery(x, d)
            seconds = time.perf_counter() - t0
            with torch.random.fork_rng(devices=fork):
                torch.manual_seed(runtime.eval_seed(self.seed))
                logits = self._run_segmenter(x, prompt)
        return source, prompt, logits, seconds

    # ------------------------------------------------------------------------------- call
    def reset_sequence(self) -> None:
        """Start a new video: forget the routing hysteresis of the previous one."""
        if self.router is not None:
            self.router.reset()

    @torch.inference_mode()
    def __call__(
        self,
        rgb: np.ndarray,
        depth: np.ndarray | None = None,
        sequence: bool = False,
        *,
        depth_m: np.ndarray | None = None,
    ) -> PipelineResult:
        """Segment one image.

        Args:
            rgb: ``(H,W,3)`` uint8, RGB order.
            depth: optional depth as stored (near = 0): ``(H,W)`` uint8, 16-bit (``/256``) or
                float on the 8-bit scale, or grey stored as ``(H,W,C)``; decoded by
                :func:`~geomprompt.data.dataset.decode_depth` and resized to the image with a
                warning unless ``strict``. Metric depth (a sensor's metres) goes through
                ``depth_m`` (or :meth:`encode_depth`); float depth that reads as metres
                (fractional values, none above 20) is refused; files through
                :func:`geomprompt.read_depth`. With ``route="auto"`` any sensor failure may come
                (NaN, all zero, another size, ...): it is judged, never refused.
            depth_m: instead of ``depth``, metric depth: ``(H,W)`` float metres, holes NaN, 0
                or inf (e.g. :func:`geomprompt.read_depth_m`), encoded for the segmenter
                (:meth:`encode_depth`).
            sequence: the frame continues a video (``route="auto"``: hysteresis; call
                :meth:`reset_sequence` before a new video).
        """
        self._check_rgb(rgb)
        _check_not_metres(depth)
        if depth_m is not None:
            depth = self._metric_input(depth, depth_m)
        notes: list[str] = []
        h, w = rgb.shape[:2]
        trust, decision = self.trust_depth, None
        if self.route is not None:
            from geomprompt.routing.inference import route_frame

            decision = route_frame(self, depth, (h, w), sequence)
            trust = decision.route == "sensor"
            depth = None if decision.route == "geomprompt" else decision.depth_u8
        depth_u8 = self._depth_u8(depth, (h, w), notes) if depth is not None else None
        x, d = self._inputs(rgb, depth_u8)
        self._check_modules(d, trust)
        t0 = time.perf_counter()
        source, prompt, logits, prompt_s = self._forward(x, d, trust)
        logits = logits[0, :, :h, :w].float().cpu()
        total_s = time.perf_counter() - t0
        grey = prompt_to_depth(prompt[0, 0, :h, :w].float()).clamp(0, 255)
        timings = {"prompt": prompt_s * 1e3, "segmenter": (total_s - prompt_s) * 1e3}
        timings["total"] = total_s * 1e3
        if decision is not None:
            timings["health"] = decision.health.ms
        return PipelineResult(
            labels=logits.argmax(0).numpy(),
            logits=logits,
            prompt=grey.round().to(torch.uint8).cpu().numpy(),
            depth_source=source,
            class_names=self.class_names,
            timings_ms=timings,
            warnings=notes,
            route=None if decision is None else decision.route,
            health=None if decision is None else decision.to_dict(),
        )


def _check_large(h: int, w: int) -> None:
    """An image over :data:`~geomprompt.constants.MAX_SIDE` on a side is refused; one over
    :data:`~geomprompt.constants.LARGE_PIXELS` is segmented at full size with a warning (once
    per size) that says the memory it takes and how to make it smaller."""
    from geomprompt import checks
    from geomprompt.constants import BYTES_PER_PIXEL, LARGE_PIXELS, MAX_SIDE

    gib = h * w * BYTES_PER_PIXEL / 2**30
    if max(h, w) > MAX_SIDE:
        raise ValueError(
            f"image {h}x{w} (HxW) is over {MAX_SIDE} pixels on a side (about {gib:.0f} GiB to "
            "segment at full size): downscale it first, e.g. to 480x640, the size the "
            "segmenters are trained at"
        )
    if h * w > LARGE_PIXELS:
        checks.warn_once(
            f"pipeline-large-{h}x{w}",
            f"image {h}x{w} (HxW) is segmented at full size: about {gib:.1f} GiB of memory and "
            "much longer than a 480x640 frame; downscale it first for speed (e.g. "
            "cv2.resize(rgb, (640, 480)))",
        )


def _class_names(given: list[str] | None, k: int) -> list[str]:
    """``given``, or the default names of a ``k``-class segmenter; generic names (with a
    warning) when ``given`` does not have ``k`` of them."""
    names = list(given) if given else default_class_names(k)
    if len(names) != k:
        warnings.warn(
            f"{len(names)} class names for a {k}-class segmenter; using generic names",
            stacklevel=3,
        )
        names = [f"class{i}" for i in range(k)]
    return names
