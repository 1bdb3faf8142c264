"""``geomprompt eval`` and ``geomprompt sweep``: the paper's evaluations from the command line.

Both run under ``torchrun`` as well (every process takes every N-th image; the first writes).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like 0.5,1.0, got {text!r}") from None


def _names(text: str) -> list[str]:
    return [v for v in text.replace(",", " ").split() if v]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset root (SUN RGB-D layout)")
    p.add_argument("--segmenter", required=True, help="e.g. dformer_base, geminifusion_mit_b3")
    p.add_argument(
        "--segmenter-checkpoint",
        required=True,
        help="official .pth / .pth.tar, one of our checkpoints, or a train-segmenter run folder",
    )
    p.add_argument(
        "--protocol",
        choices=("dformer", "authors", "geminifusion", "single"),
        help="inference protocol (default: dformer for DFormer, geminifusion for GeminiFusion)",
    )
    p.add_argument("--scales", type=_floats, help="test-time scales, e.g. 0.5,1,1.5")
    flip = p.add_mutually_exclusive_group()
    flip.add_argument("--flip", dest="flip", action="store_true", default=None, help="add flips")
    flip.add_argument("--no-flip", dest="flip", action="store_false", help="no flipped passes")
    p.add_argument("--short-side", type=int, help="geminifusion protocol: short side (480)")
    p.add_argument("--split", default="test", help="split file to evaluate (test)")
    p.add_argument("--max-images", type=int, help="evaluate only the first N images")
    p.add_argument("--device", default=None, help="auto (default), cpu or cuda")
    p.add_argument("--no-amp", action="store_true", help="no float16 autocast on CUDA")
    p.add_argument("--seed", type=int, default=12345, help="corruption / decoder seed (12345)")
    p.add_argument("--workers", type=int, default=2, help="image-reading processes (2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_eval(p: argparse.ArgumentParser) -> None:
    from geomprompt.evaluation.depth_sources import DEPTH_SOURCES

    _common(p)
    p.add_argument(
        "--depth-source",
        required=True,
        choices=tuple(DEPTH_SOURCES),
        help="; ".join(f"{k}: {v}" for k, v in DEPTH_SOURCES.items()),
    )
    p.add_argument("--prompt-checkpoint", help="geomprompt / recovery checkpoint or run folder")
    p.add_argument("--corruption", help="broken / recovery: quantize, hole, dropout, noise, ...")
    p.add_argument("--severity", type=float, help="broken / recovery: severity in [0, 1]")
    p.add_argument(
        "--depth-model",
        help="da2*: local model folder or cached HF id; metric3d: the ONNX file",
    )
    p.add_argument("--focal", type=float, help="metric3d: focal length in pixels (518.86)")
    p.add_argument("--examples", type=int, default=0, help="save N examples for figures (.npz)")
    p.add_argument("--label", help="tag stored in the result (e.g. an ablation name)")
    p.add_argument("--output", required=True, help="result JSON to write")


def _setup(device: str | None):
    from geomprompt.training import distributed as D

    return D.setup(device)


def _run_eval(args: argparse.Namespace) -> int:
    from geomprompt.evaluation.evaluate import evaluate, save_examples
    from geomprompt.training import distributed as D
    from geomprompt.utils import write_json

    if args.severity is not None and not 0.0 <= args.severity <= 1.0:
        raise ValueError(f"--severity must be in [0, 1], got {args.severity}")
    info = _setup(args.device)
    try:
        result = evaluate(
            args.data,
            args.segmenter,
            args.segmenter_checkpoint,
            args.depth_source,
            prompt_checkpoint=args.prompt_checkpoint,
            corruption=args.corruption,
            severity=args.severity,
            protocol=args.protocol,
            split=args.split,
            max_images=args.max_images,
            device=info.device,
            scales=args.scales,
            flip=args.flip,
            short_side=args.short_side,
            amp=not args.no_amp,
            seed=args.seed,
            depth_model=args.depth_model,
            focal=args.focal,
            examples=args.examples if info.is_main else 0,
            label=args.label,
            num_workers=args.workers,
            progress=not args.no_progress,
        )
        if info.is_main:
            out = Path(args.output)
            examples = result.pop("examples", None)
            if examples:
                npz = out.with_suffix(".examples.npz")
                save_examples(npz, examples)
                result["examples_file"] = str(npz.resolve())
            write_json(out, result)
            cons = f"(all classes; {result['miou_present']:.2f} over present classes)"
            print(
                f"{result['segmenter']} / {result['depth_source']} / {result['protocol']}: "
                f"mIoU {result['miou']:.2f} {cons}, PA {result['pixel_accuracy']:.2f}, "
                f"mAcc {result['mean_accuracy']:.2f} on {result['num_images']} images -> {out}"
            )
        D.barrier(info)
    finally:
        D.teardown()
    return 0


def _add_sweep(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--prompt-checkpoint", help="the GeomPrompt-Recovery checkpoint or run folder")
    p.add_argument("--corruptions", type=_names, help="comma list (default: all seven)")
    p.add_argument("--severities", type=_floats, help="comma list (default 0.1,0.2,...,0.9)")
    p.add_argument(
        "--sources", type=_names, default=["broken", "recovery"], help="broken,recovery (default)"
    )
    p.add_argument(
        "--references", type=_names, default=[], help="clean reference lines, e.g. gt,zeros"
    )
    p.add_argument("--no-resume", action="store_true", help="recompute cached cells")
    p.add_argument("--out", required=True, help="output folder")


def _run_sweep(args: argparse.Namespace) -> int:
    from geomprompt.evaluation.sweep import DEFAULT_SEVERITIES, run_sweep
    from geomprompt.training import distributed as D

    bad = [s for s in args.sources if s not in ("broken", "recovery")]
    if bad:
        raise ValueError(f"--sources takes broken and/or recovery, got {bad}")
    info = _setup(args.device)
    try:
        rows = run_sweep(
            args.data,
            args.segmenter,
            args.segmenter_checkpoint,
            args.prompt_checkpoint,
            args.out,
            corruptions=args.corruptions,
            severities=args.severities or DEFAULT_SEVERITIES,
            sources=args.sources,
            references=args.references,
            protocol=args.protocol,
            split=args.split,
            max_images=args.max_images,
            device=info.device,
            resume=not args.no_resume,
            progress=not args.no_progress,
            scales=args.scales,
            flip=args.flip,
            short_side=args.short_side,
            amp=not args.no_amp,
            seed=args.seed,
            num_workers=args.workers,
        )
        if info.is_main:
            print(f"{len(rows)} cells -> {Path(args.out) / 'sweep.csv'}")
    finally:
        D.teardown()
    return 0


COMMANDS = {
    "eval": ("evaluate a frozen segmenter with one depth source", _add_eval, _run_eval),
    "sweep": (
        "robustness sweep: corruptions x severities, degraded depth vs Recovery",
        _add_sweep,
        _run_sweep,
    ),
}
