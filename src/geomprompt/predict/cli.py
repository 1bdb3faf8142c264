"""``geomprompt predict``: segment images, folders and videos with a frozen segmenter.

    geomprompt predict --segmenter dformer_base --segmenter-checkpoint SUNRGBD_DFormer_Base.pth \
        --prompt-checkpoint runs/gp photos/ clip.mp4 --out predictions/

Flags come from :class:`~geomprompt.predict.config.PredictConfig`; the resolved config is written
to ``OUT/config.yaml``.
"""

from __future__ import annotations

import argparse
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
    (:func:`~geomprompt.predict.saving.save_result`); a folder's images go to ``OUT/<folder>/``;
    a video's frames to ``OUT/<video>/frame_NNNNNN_*.png`` with one ``OUT/<video>.json``. Also
    ``OUT/predictions.json`` (every output) and ``OUT/config.yaml`` (the resolved config).

    Returns:
        One entry per image or video written.
    """
    from tqdm import tqdm

    from geomprompt.config import write_config
    from geomprompt.predict.sources import frame_sources
    from geomprompt.utils import write_json

    jobs = _check_inputs(cfg)
    pipe = _pipeline(cfg)
    out = Path(cfg.out)
    write_config(cfg, out / "config.yaml")
    done: list[dict[str, Any]] = []
    for source in frame_sources(jobs, out, cfg.every, cfg.max_frames):
        if source.sequence:
            pipe.reset_sequence()
        frames = source.frames(raw=cfg.route is not None)  # routing decodes the depth itself
        if source.bar is not None:
            frames = tqdm(frames, **source.bar)
        records = []
        for frame in frames:
            result = pipe(frame.rgb, frame.depth, sequence=source.sequence)
            records.append(source.save(frame, result, pipe.info))
        done += source.finish(records, pipe)
    write_json(out / "predictions.json", {"outputs": done})
    return done


def _check_inputs(cfg: PredictConfig) -> list[tuple[str, Path, Path | None]]:
    """The checks before any model loads; the ``(kind, path, depth)`` of every input."""
    from geomprompt import checks
    from geomprompt.config import check_config
    from geomprompt.predict.io import depth_for, images_in, input_jobs, read_depth

    check_config(cfg)
    checks.output_folder("--out", cfg.out)
    jobs = list(input_jobs(list(cfg.inputs), cfg.depth))  # check every input before loading models
    checks.checkpoints_in_use(cfg, "predict")
    # Each image's depth (a folder's first one) is decoded now, as the dataset decodes it, so
    # a colour image (an error) or a 16-bit depth in millimetres (a warning, said by the
    # decoder once per run) is reported before the models load.
    depths = [depth for kind, _, depth in jobs if kind == "image" and depth is not None]
    depths += [
        depth_for(depth, images_in(path)[0].stem)
        for kind, path, depth in jobs
        if kind == "folder" and depth is not None
    ]
    if cfg.route != "auto":  # auto judges undecodable depth instead of refusing it
        for depth in depths:
            read_depth(depth)
    return jobs


def _pipeline(cfg: PredictConfig) -> Any:
    """The :class:`~geomprompt.predict.Pipeline` ``cfg`` asks for."""
    from geomprompt.predict.pipeline import Pipeline

    return Pipeline.from_checkpoints(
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
