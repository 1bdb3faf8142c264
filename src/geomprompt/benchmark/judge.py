"""The quality judge of the fast paths: a trained frozen segmenter and a trained GeomPrompt.

Part of the reimplementation of "GeomPrompt" (authors' code kja7/geomprompt, MIT licence).
Random weights time a model faithfully but cannot judge a path's accuracy: a random segmenter
ignores its depth input and a random prompt module's errors are not a trained one's. The judge is
the output folder of ``geomprompt demo --out DIR`` (or any folder in its layout: ``DIR/data`` in
the SUN RGB-D layout, ``DIR/runs/<segmenter>/segmenter`` and ``DIR/runs/<segmenter>/geomprompt``
checkpoints). Each prompt path is applied to the judge's GeomPrompt with the same recipe as to the
timed model (INT8 calibrated on the judge data's train frames) and compared with eager fp32 on the
test split: the fraction of pixels segmented the same through the judge's frozen segmenter and
the change of mIoU (percentage points, single scale).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Judge", "judge_paths", "load_judge"]


@dataclass
class Judge:
    """A trained segmenter + GeomPrompt and the test frames they are compared on.

    Attributes:
        folder: where it was found.
        segmenter_name: the registered segmenter.
        segmenter: the frozen segmenter (eval mode).
        prompt: the GeomPrompt module (eval mode).
        frames: ``(rgb (1,3,H,W) normalised, zero-padded to a common size; label (H,W) int64
            with 255 outside the image)``.
        data: the dataset folder (its train split calibrates INT8).
        class_names: the segmenter's classes.
    """

    folder: Path
    segmenter_name: str
    segmenter: nn.Module
    prompt: nn.Module
    frames: list[tuple[Tensor, Tensor]]
    data: Path
    class_names: list[str]

    def describe(self) -> dict[str, Any]:
        h, w = self.frames[0][0].shape[-2:]
        return {
            "folder": str(self.folder),
            "segmenter": self.segmenter_name,
            "frames": len(self.frames),
            "frame_hw": [int(h), int(w)],
        }


def _prompt_run(runs: Path) -> Path | None:
    from geomprompt.models.io import is_geomprompt_checkpoint, read_config

    for cand in sorted(p for p in runs.iterdir() if p.is_dir() and p.name != "segmenter"):
        if is_geomprompt_checkpoint(cand):
            cfg = read_config(cand)
            if cfg.get("method", "geomprompt") == "geomprompt":
                return cand
    return None


def load_judge(
    folder: str | Path, segmenter: str | None = None, max_images: int | None = None
) -> Judge:
    """The judge in ``folder`` (see the module docstring); ``segmenter`` picks one of its
    segmenters (default: the first with both checkpoints, DFormer first)."""
    from geomprompt.data.dataset import RGBDDataset
    from geomprompt.data.transforms import normalize_rgb, pad_to_multiple
    from geomprompt.models.io import load_prompt
    from geomprompt.models.official import load_segmenter_model
    from geomprompt.models.segmenter import FrozenSegmenter

    root = Path(folder)
    layout = "DIR/data (SUN RGB-D layout) and DIR/runs/<segmenter>/{segmenter,geomprompt}"
    if not (root / "data").is_dir() or not (root / "runs").is_dir():
        raise FileNotFoundError(
            f"--judge {root}: expected a finished `geomprompt demo --out {root}` ({layout})"
        )
    names = [segmenter] if segmenter else sorted(p.name for p in (root / "runs").iterdir())
    names.sort(key=lambda n: not n.startswith("dformer"))
    for name in names:
        runs = root / "runs" / name
        prompt_dir = _prompt_run(runs) if runs.is_dir() else None
        if prompt_dir is not None and (runs / "segmenter").is_dir():
            break
    else:
        raise FileNotFoundError(
            f"--judge {root}: no segmenter with both a trained segmenter and a GeomPrompt "
            f"checkpoint ({layout}); wait for the demo to train them"
        )
    seg = FrozenSegmenter(load_segmenter_model(name, runs / "segmenter")).eval()
    prompt = load_prompt(prompt_dir, "geomprompt", name).module.eval()
    ds = RGBDDataset(root / "data", "test")
    count = len(ds) if max_images is None else min(max_images, len(ds))
    raw = [ds.load(i) for i in range(count)]
    hp = max(-(-s["rgb"].shape[0] // 32) * 32 for s in raw)
    wp = max(-(-s["rgb"].shape[1] // 32) * 32 for s in raw)
    frames = []
    for s in raw:
        h, w = s["label"].shape
        rgb = F.pad(normalize_rgb(s["rgb"])[None], (0, wp - w, 0, hp - h))
        label = torch.full((hp, wp), 255, dtype=torch.int64)
        label[:h, :w] = torch.from_numpy(s["label"].astype("int64"))
        frames.append((pad_to_multiple(rgb, 32), label))
    return Judge(root, name, seg, prompt, frames, root / "data", list(ds.classes))


def judge_paths(
    judge: Judge,
    names: list[str],
    calibration_frames: int = 300,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Each prompt path on the judge against eager fp32.

    Returns:
        ``{name: {"agreement", "miou_fp32", "miou", "miou_change", "max_abs_prompt_diff"}}``
        (agreement over the image pixels of every test frame; mIoU in percent, single scale),
        or ``{name: {"error": ...}}`` for a path that could not be built.
    """
    from geomprompt import runtime
    from geomprompt.benchmark.fast import build_fast_path
    from geomprompt.evaluation.metrics import confusion_matrix, metrics_from_confusion
    from geomprompt.export.openvino import calibration_inputs

    say = progress or (lambda _msg: None)
    k = len(judge.class_names)
    example = judge.frames[0][0]
    hw = tuple(example.shape[-2:])

    def segment(rgb: Tensor, prompt: Tensor) -> Tensor:
        torch.manual_seed(runtime.eval_seed(seed))
        return judge.segmenter(rgb, prompt=prompt).argmax(1)[0]

    out: dict[str, dict[str, Any]] = {}
    with torch.inference_mode():
        refs = []
        cm_ref = torch.zeros(k, k, dtype=torch.int64)
        for rgb, label in judge.frames:
            prompt = judge.prompt(rgb)[0].float()
            pred = segment(rgb, prompt)
            cm_ref += confusion_matrix(pred, label, k)
            refs.append((prompt, pred))
        miou_ref = float(metrics_from_confusion(cm_ref, judge.class_names)["miou"])
        calib = None
        for name in names:
            say(f"judging {name} through the trained {judge.segmenter_name}")
            if name == "openvino_int8" and calib is None:
                calib = calibration_inputs(["rgb"], judge.data, calibration_frames, hw)
            try:
                fn = build_fast_path(name, judge.prompt, example, calibration=calib)
            except Exception as err:  # a path this machine cannot run
                out[name] = {"error": f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"}
                continue
            same = total = 0
            diff = 0.0
            cm = torch.zeros(k, k, dtype=torch.int64)
            for (rgb, label), (ref_prompt, ref_pred) in zip(judge.frames, refs):
                prompt = fn(rgb).float()
                diff = max(diff, float((prompt - ref_prompt).abs().max()))
                pred = segment(rgb, prompt)
                inside = label != 255
                same += int((pred == ref_pred)[inside].sum())
                total += int(inside.sum())
                cm += confusion_matrix(pred, label, k)
            miou = float(metrics_from_confusion(cm, judge.class_names)["miou"])
            out[name] = {
                "agreement": same / max(total, 1),
                "miou_fp32": miou_ref,
                "miou": miou,
                "miou_change": miou - miou_ref,
                "max_abs_prompt_diff": diff,
            }
    return out


def apply_judge(
    folder: str | Path,
    paths: dict[str, dict[str, Any]],
    names: list[str],
    calibration_frames: int = 300,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Judge ``names`` with the judge in ``folder`` and record it in the fast-path infos
    ``paths`` (in place): ``judge`` (the :func:`judge_paths` record), and ``seg_agreement``
    becomes the judged agreement (the random-weight one moves to ``seg_agreement_random``), so
    the fastest path is chosen by the trained judge. Returns the judge's description."""
    judge = load_judge(folder)
    results = judge_paths(judge, names, calibration_frames, seed, progress)
    for name, info in paths.items():
        result = results.get(name)
        if result is None:
            continue
        info["judge"] = result
        if "seg_agreement" in info:
            info["seg_agreement_random"] = info["seg_agreement"]
        info["seg_agreement"] = result.get("agreement", 0.0)
    return judge.describe()
