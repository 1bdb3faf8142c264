"""``geomprompt export`` (ONNX graphs) and ``geomprompt predict`` (images, folders, videos)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v"}


# ------------------------------------------------------------------------------------- export
def _add_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", default="onnx", choices=("onnx",), help="export format")
    p.add_argument(
        "--prompt-checkpoint",
        required=True,
        help="GeomPrompt or GeomPrompt-Recovery checkpoint (folder, weights file or run folder)",
    )
    p.add_argument("--segmenter", help="also export this frozen segmenter into the same graph")
    p.add_argument("--segmenter-checkpoint", help="its weights (official .pth or ours)")
    p.add_argument("--out", required=True, help="output .onnx file")
    p.add_argument("--example-size", default="480x640", help="tracing size HxW (/32)")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument(
        "--nmf-bases",
        default="fixed",
        choices=("fixed", "input"),
        help="DFormer's random NMF bases: a fixed seeded tensor in the graph, or a graph input",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the fixed NMF bases")
    p.add_argument("--atol", type=float, default=None, help="verification absolute tolerance")
    p.add_argument("--rtol", type=float, default=None, help="verification relative tolerance")
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime check")
    p.add_argument("--dynamo", action="store_true", help="use the torch.export-based exporter")


def _run_export(args: argparse.Namespace) -> int:
    from geomprompt.export import onnx as gx
    from geomprompt.models.io import CheckpointError, from_pretrained, read_config
    from geomprompt.utils import parse_hw

    if not Path(args.prompt_checkpoint).exists():
        raise FileNotFoundError(f"--prompt-checkpoint {args.prompt_checkpoint} does not exist")
    hw = parse_hw(args.example_size)
    if hw[0] % 32 or hw[1] % 32:
        raise ValueError(f"--example-size {args.example_size}: both sides must be multiples of 32")
    config = read_config(args.prompt_checkpoint)
    module = from_pretrained(args.prompt_checkpoint).eval()
    if getattr(module, "family", None) != "geomprompt":
        raise CheckpointError(
            f"{args.prompt_checkpoint} holds {config['model']}, not a GeomPrompt module"
        )
    if (args.segmenter is None) != (args.segmenter_checkpoint is None):
        raise ValueError("pass --segmenter and --segmenter-checkpoint together (or neither)")
    if args.segmenter:
        from geomprompt.models.official import load_segmenter
        from geomprompt.models.segmenter import FrozenSegmenter

        trained_for = config.get("segmenter")
        if trained_for is not None and trained_for != args.segmenter:
            raise CheckpointError(
                f"{args.prompt_checkpoint} was trained for {trained_for}, not {args.segmenter}: "
                f"pass --segmenter {trained_for} or a prompt trained for {args.segmenter}"
            )
        seg = FrozenSegmenter(load_segmenter(args.segmenter, args.segmenter_checkpoint))
        wrapper = gx.SegmentOnnxModel(module, seg, nmf_bases=args.nmf_bases, seed=args.seed)
    else:
        wrapper = gx.PromptOnnxModel(module)
    path = gx.export_onnx(wrapper, args.out, example_hw=hw, opset=args.opset, dynamo=args.dynamo)
    names = gx._input_names(wrapper)
    print(f"wrote {path} (inputs {', '.join(names)}; dynamic batch, height and width)")
    if args.no_verify:
        return 0
    atol = gx.ATOL if args.atol is None else args.atol
    rtol = gx.RTOL if args.rtol is None else args.rtol
    sizes = [hw, (hw[0] + 32, hw[1] + 64)]
    result = gx.verify_onnx(path, wrapper, sizes, atol=atol, rtol=rtol)
    print(f"onnxruntime vs eager on random inputs: {result['rule']} (atol={atol:g}, rtol={rtol:g})")
    for c in result["checks"]:
        extra = f", argmax agreement {c['argmax_agreement']:.4%}" if "argmax_agreement" in c else ""
        print(
            f"  {c['hw'][0]}x{c['hw'][1]}: max |diff| {c['max_abs_diff']:.3g} <= {c['bound']:.3g}: "
            f"{'ok' if c['ok'] else 'FAILED'}{extra}"
        )
    if isinstance(wrapper, gx.SegmentOnnxModel) and wrapper.nmf:
        spread = gx.nmf_bases_spread(wrapper, hw)
        print(
            f"  (DFormer's own per-call NMF redraw moves the logits by up to "
            f"{spread['max_abs_diff']:.3g}, argmax agreement {spread['argmax_agreement']:.2%}; "
            f"the graph uses {args.nmf_bases} bases)"
        )
    if not result["passed"]:
        print("verification FAILED", file=sys.stderr)
        return 1
    return 0


# ------------------------------------------------------------------------------------ predict
def _add_predict(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="images, folders or video files")
    p.add_argument("--segmenter", required=True, help="e.g. dformer_base, geminifusion_mit_b3")
    p.add_argument("--segmenter-checkpoint", required=True, help="official .pth or ours")
    p.add_argument("--prompt-checkpoint", help="GeomPrompt checkpoint (used without depth)")
    p.add_argument("--recovery-checkpoint", help="GeomPrompt-Recovery checkpoint (with depth)")
    p.add_argument(
        "--depth", nargs="+", help="one depth per INPUT (an image, or a folder matched by name)"
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--trust-depth", action="store_true", help="feed --depth as it is")
    p.add_argument("--strict", action="store_true", help="error when a depth size differs")
    p.add_argument("--device", default=None, help="cpu, cuda or auto")
    p.add_argument("--every", type=int, default=1, help="video: process every N-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="video: stop after N frames")
    p.add_argument("--seed", type=int, default=0, help="seed of DFormer's NMF bases")


def read_image(path: Path) -> np.ndarray:
    """An image file -> ``(H,W,3)`` uint8 RGB, with a clear error when it cannot be read."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {path}: not an image file OpenCV can decode")
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: Path) -> np.ndarray:
    """A depth image (8 or 16 bit, grey or RGB(A) with the value in channel 0) -> array."""
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise ValueError(f"cannot read depth image {path}")
    return d if d.ndim == 2 else d[..., 2]  # OpenCV's BGR(A): channel 0 of the RGB image


def iter_video(path: Path, every: int = 1, max_frames: int | None = None):
    """``(index, rgb)`` frames of a video file; a clear error when it cannot be decoded."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read() if cap.isOpened() else (False, None)
    if not ok:
        cap.release()
        raise ValueError(f"cannot read video {path}: OpenCV could not decode a frame")
    index = done = 0
    try:
        while ok:
            if index % every == 0:
                yield index, np.ascontiguousarray(frame[..., ::-1])
                done += 1
                if max_frames is not None and done >= max_frames:
                    return
            ok, frame = cap.read()
            index += 1
    finally:
        cap.release()


def _images_in(folder: Path) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise ValueError(f"folder {folder} holds no images ({', '.join(sorted(IMAGE_EXTS))})")
    return files


def _depth_for(folder: Path, stem: str) -> Path:
    matches = [p for p in folder.iterdir() if p.stem == stem and p.suffix.lower() in IMAGE_EXTS]
    if not matches:
        raise FileNotFoundError(f"no depth named {stem}.* in {folder} for the image {stem}")
    return matches[0]


def _jobs(inputs: list[str], depths: list[str] | None) -> Iterator[tuple[str, Path, Path | None]]:
    if depths is not None and len(depths) != len(inputs):
        raise ValueError(f"--depth got {len(depths)} paths for {len(inputs)} inputs: give one each")
    for i, name in enumerate(inputs):
        path = Path(name)
        if not path.exists():
            raise FileNotFoundError(f"input {path} does not exist")
        depth = Path(depths[i]) if depths else None
        if depth is not None and not depth.exists():
            raise FileNotFoundError(f"depth {depth} does not exist")
        if path.is_dir():
            kind = "folder"
        elif path.suffix.lower() in VIDEO_EXTS:
            kind = "video"
            if depth is not None:
                raise ValueError(f"{path}: depth for videos is not supported; drop its --depth")
        else:
            kind = "image"
        if kind == "folder" and depth is not None and not depth.is_dir():
            raise ValueError(f"{path} is a folder, so its --depth {depth} must be a folder too")
        yield kind, path, depth


def _unique(stem: str, used: set[str]) -> str:
    name, k = stem, 1
    while name in used:
        name, k = f"{stem}_{k}", k + 1
    used.add(name)
    return name


def _run_predict(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from geomprompt.pipeline import Pipeline, save_result
    from geomprompt.utils import write_json

    if args.every < 1:
        raise ValueError("--every must be >= 1")
    jobs = list(_jobs(args.inputs, args.depth))  # validate every input before loading models
    pipe = Pipeline.from_checkpoints(
        segmenter=args.segmenter,
        segmenter_checkpoint=args.segmenter_checkpoint,
        prompt_checkpoint=args.prompt_checkpoint,
        recovery_checkpoint=args.recovery_checkpoint,
        device=args.device,
        trust_depth=args.trust_depth,
        strict=args.strict,
        seed=args.seed,
    )
    out = Path(args.out)
    used: set[str] = set()
    done: list[dict[str, Any]] = []
    for kind, path, depth in jobs:
        if kind == "image":
            rgb = read_image(path)
            d = read_depth(depth) if depth is not None else None
            stem = _unique(path.stem, used)
            extra = {"input": str(path), "depth": None if depth is None else str(depth)}
            files = save_result(pipe(rgb, d), rgb, out, stem, {**extra, **pipe.info})
            done.append({**extra, **files})
        elif kind == "folder":
            sub = out / _unique(path.name, used)
            for img in tqdm(_images_in(path), desc=path.name, unit="img", file=sys.stderr):
                rgb = read_image(img)
                dpath = _depth_for(depth, img.stem) if depth is not None else None
                d = read_depth(dpath) if dpath is not None else None
                extra = {"input": str(img), "depth": None if dpath is None else str(dpath)}
                files = save_result(pipe(rgb, d), rgb, sub, img.stem, {**extra, **pipe.info})
                done.append({**extra, **files})
        else:
            stem = _unique(path.stem, used)
            frames = []
            bar = tqdm(desc=path.name, unit="frame", file=sys.stderr)
            for index, rgb in iter_video(path, args.every, args.max_frames):
                result = pipe(rgb)
                files = save_result(result, rgb, out / stem, f"frame_{index:06d}", write_json=False)
                frames.append({"frame": index, **result.summary(), **files})
                bar.update(1)
            bar.close()
            summary = {"input": str(path), **pipe.info, "class_names": pipe.class_names}
            summary["frames"] = frames
            done.append(
                {"input": str(path), "summary": str(write_json(out / f"{stem}.json", summary))}
            )
    write_json(out / "predictions.json", {"outputs": done})
    print(f"wrote {len(done)} result(s) to {out}")
    return 0


COMMANDS = {
    "export": (
        "export GeomPrompt (optionally with its segmenter) to ONNX",
        _add_export,
        _run_export,
    ),
    "predict": (
        "segment images, folders or videos with a frozen segmenter",
        _add_predict,
        _run_predict,
    ),
}
