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
    and the overlay shows the route in a banner; videos and recordings get the routing
    hysteresis.

    Per image: ``<stem>_labels.png``, ``_overlay.png``, ``_prompt.png`` and ``<stem>.json``
    (:func:`~geomprompt.predict.saving.save_result`); a folder's images go to ``OUT/<folder>/``;
    a video's frames to ``OUT/<video>/frame_NNNNNN_*.png`` with one ``OUT/<video>.json``; a
    recording's labels, overlay and routes to the ROS 2 bag ``OUT/<recording>/`` with one
    ``OUT/<recording>.json`` (docs/recordings.md). Also ``OUT/predictions.json`` (every
    output) and ``OUT/config.yaml`` (the resolved config). ``--out FILE.mcap`` (one recording):
    that file only.

    Returns:
        One entry per image, video or recording written.
    """
    from tqdm import tqdm

    from geomprompt.config import write_config
    from geomprompt.outputs import removed_on_failure
    from geomprompt.recordings.bag import RecordingError
    from geomprompt.utils import write_json

    sources, outputs = _check_inputs(cfg)
    pipe = _pipeline(cfg)
    out = Path(cfg.out)
    folder = not _mcap_out(cfg)
    done: list[dict[str, Any]] = []
    damaged: list[str] = []
    with removed_on_failure(outputs, keep=(KeyboardInterrupt,)):  # Ctrl-C: valid outputs kept
        for source in sources:
            if source.sequence:
                pipe.reset_sequence()
            bar = tqdm(**source.bar) if source.bar is not None else None
            try:  # with routing, raw depth goes in: the router judges it
                records = source.run(pipe, raw=cfg.route is not None, bar=bar)
            finally:
                if bar is not None:
                    bar.close()
            done += source.finish(records, pipe)
            if getattr(source, "damage", None):
                damaged.append(f"{source.damage}; {source.target} holds the {len(records)} "
                               "frames read before it")  # fmt: skip
        if folder:
            write_json(out / "predictions.json", {"outputs": done})
            write_config(cfg, out / "config.yaml")
    if damaged:
        raise RecordingError("; ".join(damaged))
    return done


def _mcap_out(cfg: PredictConfig) -> bool:
    return str(cfg.out).lower().endswith(".mcap")


def _check_inputs(cfg: PredictConfig) -> tuple[list[Any], list[Path]]:
    """The checks before any model loads; the frame source of every input and the outputs."""
    from geomprompt import checks
    from geomprompt.config import check_config
    from geomprompt.predict.io import input_jobs
    from geomprompt.predict.sources import frame_sources

    check_config(cfg)
    _check_out_suffix(cfg)
    if not _mcap_out(cfg):
        checks.output_folder("--out", cfg.out)
    inputs = list(cfg.inputs) + ([f"camera:{cfg.camera}"] if cfg.camera is not None else [])
    jobs = list(input_jobs(inputs, cfg.depth))  # check every input before loading models
    if cfg.depth_format is not None and not any(depth for _, _, depth in jobs):
        raise ValueError(
            f"--depth-format {cfg.depth_format} names how --depth files store depth: add --depth "
            "(recordings state their own units; --depth-scale overrides them)"
        )
    _check_depth_files(cfg, jobs)
    checks.checkpoints_in_use(cfg, "predict")
    checks.segmenter_of(cfg)
    recording = _recording_outputs(cfg, jobs)
    from geomprompt.predict.outputs import claim_predict

    rerun = Path(cfg.rerun) if cfg.rerun else None
    realsense = Path(cfg.realsense_bag) if cfg.realsense_bag else None
    outputs = claim_predict(Path(cfg.out), jobs, _mcap_out(cfg), rerun, cfg.force, cfg.resume,
                            realsense)  # fmt: skip
    reading = (cfg.depth_encoding or _checkpoint_encoding(cfg), cfg.depth_scale, cfg.depth_format)
    sources = frame_sources(jobs, Path(cfg.out), cfg.every, cfg.max_frames, recording, reading)
    for source in sources:
        source.resume = cfg.resume
    return sources, outputs


#: Output file names predict does not write (it would make a folder of that name).
_NOT_WRITTEN = {".db3": "a ROS 2 bag folder is written for --out FOLDER (MCAP storage), or one "
                "file with --out FILE.mcap", ".rrd": "a Rerun recording is written with --rerun "
                "FILE.rrd next to --out", ".bag": "ROS 2 output is written: --out FILE.mcap, or "
                "--out FOLDER for a ROS 2 bag folder per recording"}  # fmt: skip


def _check_out_suffix(cfg: PredictConfig) -> None:
    """A ``ValueError`` for an ``--out`` named like a file predict does not write."""
    suffix = Path(str(cfg.out)).suffix.lower()
    if suffix in _NOT_WRITTEN and not Path(str(cfg.out)).is_dir():
        raise ValueError(
            f"--out {cfg.out}: predict does not write {suffix} files: {_NOT_WRITTEN[suffix]}"
        )


def _checkpoint_encoding(cfg: PredictConfig) -> str:
    from geomprompt.models.io import depth_encoding

    return depth_encoding(cfg.segmenter_checkpoint) or "minmax8"


def _check_depth_files(cfg: PredictConfig, jobs: list[tuple[str, Path, Path | None]]) -> None:
    """Every depth file of the images and folders is found and decoded now (a folder's every
    file, not its first), so a colour image, a missing file or a damaged one is reported before
    the models load, and every file's range is checked against its unit (warned per file);
    ``--route auto`` judges undecodable depth instead of refusing it."""
    from geomprompt.predict.io import depth_for, images_in, read_depth

    depths = [depth for kind, _, depth in jobs if kind == "image" and depth is not None]
    for kind, path, depth in jobs:
        if kind == "folder" and depth is not None:
            depths += [depth_for(depth, img.stem) for img in images_in(path)]
    for depth in depths:
        _say_units(depth, cfg)
        try:
            read_depth(depth, cfg.depth_encoding or "minmax8", cfg.depth_scale, cfg.depth_format)
        except ValueError:
            if cfg.route != "auto":
                raise


def _say_units(path: Path, cfg: PredictConfig) -> None:
    """Once per run: which unit depth files in sensor units are read in (without
    ``--depth-format``)."""
    from geomprompt import checks
    from geomprompt.predict.io import read_depth_array

    if cfg.depth_format is not None:
        return
    try:
        d = read_depth_array(path)
    except ValueError:
        return  # reported by the decoding
    if d.ndim != 2 or d.dtype.itemsize == 1 or d.size == 0:
        return
    unit = (f"{cfg.depth_scale} m per unit" if cfg.depth_scale else
            "metres" if d.dtype.kind == "f" else "millimetres")  # fmt: skip
    checks.warn_once(
        "predict-depth-units",
        f"depth {path} is {8 * d.dtype.itemsize}-bit with values {d.min()}..{d.max()}: read as "
        f"{unit} (--depth-format names a dataset's format, --depth-scale other units) and "
        f"encoded {cfg.depth_encoding or _checkpoint_encoding(cfg)} for the segmenter",
    )


def _recording_outputs(
    cfg: PredictConfig, jobs: list[tuple[str, Path, Path | None]]
) -> dict[str, Any] | None:
    """The outputs and reading options of the recordings among ``jobs``; refuses flags that
    need a recording."""
    from geomprompt.recordings import RecordingOptions

    n = sum(kind in ("recording", "realsense", "camera") for kind, _, _ in jobs)
    if _mcap_out(cfg) and (n != 1 or len(jobs) != 1):
        raise ValueError(
            f"--out {cfg.out} is an MCAP file, which holds one recording's results: give one "
            "recording as INPUT, or an output folder"
        )
    if cfg.rerun is not None and n != 1:
        raise ValueError(f"--rerun {cfg.rerun} writes one recording's results: give one recording")
    if cfg.realsense_bag is not None and any(k in ("realsense", "camera") for k, _, _ in jobs):
        raise ValueError(f"--realsense-bag {cfg.realsense_bag} is written for a recording INPUT, "
                         "not a live camera: drop it, or record the camera first")  # fmt: skip
    if cfg.realsense_bag is not None and n != 1:
        raise ValueError(f"--realsense-bag {cfg.realsense_bag} writes one recording's results: "
                         "give one recording")  # fmt: skip
    topics = ("color_topic", "depth_topic", "camera_info_topic", "max_dt", "rerun", "stamps",
              "realsense_bag")  # fmt: skip
    given = [t for t in topics if getattr(cfg, t) is not None]
    if n and cfg.route is None and cfg.prompt_checkpoint is None:
        raise ValueError(
            "a recording has frames without paired depth (dropped messages): add "
            "--prompt-checkpoint, which segments them from RGB, or --route auto"
        )
    if n == 0:
        if given:
            raise ValueError(f"--{given[0].replace('_', '-')} is read for recordings only "
                             "(.bag, .mcap, ROS 2 bag folders)")  # fmt: skip
        return None
    options = RecordingOptions(cfg.color_topic, cfg.depth_topic, cfg.camera_info_topic,
                               cfg.max_dt, cfg.depth_scale, cfg.every, cfg.max_frames,
                               cfg.stamps)  # fmt: skip
    return {"options": options, "file": Path(cfg.out) if _mcap_out(cfg) else None,
            "rerun": Path(cfg.rerun) if cfg.rerun else None, "force": cfg.force,
            "realsense_device": cfg.realsense_device,
            "realsense": Path(cfg.realsense_bag) if cfg.realsense_bag else None}  # fmt: skip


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
        depth_encoding=cfg.depth_encoding,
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
        "segment images, folders, videos or robot recordings with a frozen segmenter (and GeomPrompt)",
        _add,
        _run,
    ),
}
