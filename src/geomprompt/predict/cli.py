"""``geomprompt predict``: segment images, folders and videos with a frozen segmenter.

    geomprompt predict --segmenter dformer_base --segmenter-checkpoint SUNRGBD_DFormer_Base.pth \
        --prompt-checkpoint runs/gp photos/ clip.mp4 --out predictions/

Flags come from :class:`~geomprompt.predict.config.PredictConfig`; the resolved config is written
to ``OUT/config.yaml``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from geomprompt.config import add_config_arguments, config_from_args
from geomprompt.predict.config import PredictConfig

__all__ = ["COMMANDS", "run_predict"]


def run_predict(cfg: PredictConfig) -> list[dict[str, Any]]:
    """Segment every input of ``cfg`` and write the results under ``cfg.out``.

    With ``--route``, each result (each video frame) also records its depth health and route,
    and the overlay shows the route in a banner; videos get the routing hysteresis.

    Per image: ``<stem>_labels.png``, ``_overlay.png``, ``_prompt.png`` and ``<stem>.json``
    (:func:`~geomprompt.predict.pipeline.save_result`); a folder's images go to ``OUT/<folder>/``;
    a video's frames to ``OUT/<video>/frame_NNNNNN_*.png`` with one ``OUT/<video>.json``. Also
    ``OUT/predictions.json`` (every output) and ``OUT/config.yaml`` (the resolved config).

    Returns:
        One entry per image or video written.
    """
    from tqdm import tqdm

    from geomprompt import checks
    from geomprompt.config import check_config, write_config
    from geomprompt.predict.io import (
        DepthFrames,
        _depth_for,
        _images_in,
        _jobs,
        _unique,
        iter_video,
        read_depth,
        read_depth_array,
        read_image,
    )
    from geomprompt.predict.pipeline import Pipeline, save_result
    from geomprompt.utils import write_json

    check_config(cfg)
    checks.output_folder("--out", cfg.out)
    jobs = list(_jobs(list(cfg.inputs), cfg.depth))  # check every input before loading models
    checks.checkpoints_in_use(cfg, "predict")
    # Each image's depth (a folder's first one) is decoded now, as the dataset decodes it, so
    # a colour image (an error) or a 16-bit depth in millimetres (a warning, said by the
    # decoder once per run) is reported before the models load.
    depths = [depth for kind, _, depth in jobs if kind == "image" and depth is not None]
    depths += [
        _depth_for(depth, _images_in(path)[0].stem)
        for kind, path, depth in jobs
        if kind == "folder" and depth is not None
    ]
    if cfg.route != "auto":  # auto judges undecodable depth instead of refusing it
        for depth in depths:
            read_depth(depth)
    reader = read_depth_array if cfg.route is not None else read_depth  # routing decodes itself
    pipe = Pipeline.from_checkpoints(
        segmenter=cfg.segmenter,
        segmenter_checkpoint=cfg.segmenter_checkpoint,
        prompt_checkpoint=cfg.prompt_checkpoint,
        recovery_checkpoint=cfg.recovery_checkpoint,
        device=cfg.device,
        precision=cfg.precision,
        seed=cfg.seed,
        trust_depth=cfg.trust_depth,
        strict=cfg.strict,
        backend=cfg.backend,
        prompt_graph=cfg.prompt_graph,
        **({"route": cfg.route, "router": cfg.router} if cfg.route is not None else {}),
    )
    out = Path(cfg.out)
    write_config(cfg, out / "config.yaml")
    used: set[str] = set()
    done: list[dict[str, Any]] = []
    for kind, path, depth in jobs:
        if kind == "image":
            rgb = read_image(path)
            d = reader(depth) if depth is not None else None
            stem = _unique(path.stem, used)
            extra = {"input": str(path), "depth": None if depth is None else str(depth)}
            files = save_result(pipe(rgb, d), rgb, out, stem, {**extra, **pipe.info})
            done.append({**extra, **files})
        elif kind == "folder":
            sub = out / _unique(path.name, used)
            for img in tqdm(_images_in(path), desc=path.name, unit="img", file=sys.stderr):
                rgb = read_image(img)
                dpath = _depth_for(depth, img.stem) if depth is not None else None
                d = reader(dpath) if dpath is not None else None
                extra = {"input": str(img), "depth": None if dpath is None else str(dpath)}
                files = save_result(pipe(rgb, d), rgb, sub, img.stem, {**extra, **pipe.info})
                done.append({**extra, **files})
        else:
            stem = _unique(path.stem, used)
            frames = []
            bar = tqdm(desc=path.name, unit="frame", file=sys.stderr)
            depth_of = DepthFrames(depth, raw=cfg.route is not None) if depth is not None else None
            pipe.reset_sequence()
            for index, rgb in iter_video(path, cfg.every, cfg.max_frames):
                d = depth_of(index) if depth_of is not None else None
                result = pipe(rgb, d, sequence=True) if cfg.route is not None else pipe(rgb, d)
                files = save_result(result, rgb, out / stem, f"frame_{index:06d}", write_json=False)
                frames.append({"frame": index, **result.summary(), **files})
                bar.update(1)
            bar.close()
            summary = {"input": str(path), **pipe.info, "class_names": pipe.class_names}
            summary["depth"] = None if depth is None else str(depth)
            summary["frames"] = frames
            done.append(
                {"input": str(path), "summary": str(write_json(out / f"{stem}.json", summary))}
            )
    write_json(out / "predictions.json", {"outputs": done})
    return done


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, PredictConfig)


def _run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args, PredictConfig)
    done = run_predict(cfg)
    print(f"wrote {len(done)} result(s) to {cfg.out}")
    return 0


COMMANDS = {
    "predict": (
        "segment images, folders or videos with a frozen segmenter (and GeomPrompt)",
        _add,
        _run,
    ),
}
