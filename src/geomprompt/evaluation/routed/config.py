"""Configs of ``geomprompt fit-router`` and ``geomprompt stream-eval``: their flags, YAML keys
and the ``config.yaml`` written beside their outputs."""

from __future__ import annotations

from dataclasses import dataclass

from geomprompt.config import (
    data_field,
    device_field,
    force_field,
    option,
    out_field,
    precision_field,
    prompt_checkpoint_field,
    recovery_checkpoint_field,
    seed_field,
    segmenter_checkpoint_field,
    segmenter_field,
    workers_field,
)
from geomprompt.constants import EVAL_PROTOCOLS

__all__ = ["FitRouterConfig", "RoutingOptions", "StreamEvalConfig"]


@dataclass
class RoutingOptions:
    """What fitting and evaluating a router both take: data, segmenter, the two modules."""

    data: str | None = data_field()
    segmenter: str | None = segmenter_field(required=True)
    segmenter_checkpoint: str | None = segmenter_checkpoint_field(required=True)
    prompt_checkpoint: str | None = prompt_checkpoint_field(
        required=True, help="GeomPrompt checkpoint (the route for missing depth)"
    )
    recovery_checkpoint: str | None = recovery_checkpoint_field(
        required=True, help="GeomPrompt-Recovery checkpoint (the route for degraded depth)"
    )
    protocol: str | None = option(
        None,
        "inference protocol: dformer, authors, geminifusion or single (none: the segmenter "
        "family's protocol in the paper)",
        choices=EVAL_PROTOCOLS,
    )
    max_images: int | None = option(None, "use only the first N images (none: all)")
    passes: int = option(1, "frames per image: the stream goes over the images this many times")
    burst: float = option(
        1.0, "mean run length of a condition (1: each frame drawn on its own; e.g. 6 for video)"
    )
    device: str = device_field()
    precision: str = precision_field()
    seed: int = seed_field("stream seed: conditions, corruption draws, NMF bases (0: default)")
    workers: int = workers_field()
    progress: bool = option(True, "progress bars")

    def check(self) -> None:
        from geomprompt import checks as c

        c.at_least(self, 1, "max_images", "passes", "burst")
        c.at_least(self, 0, "seed", "workers")


@dataclass
class FitRouterConfig(RoutingOptions):
    """``geomprompt fit-router``: train the health head on the train split's free corruption
    labels and fit the route thresholds on a validation stream to maximise its mIoU."""

    val_data: str | None = option(None, "dataset folder of the validation stream (none: --data)")
    val_split: str = option(
        "auto",
        "validation images: auto (the images `geomprompt train` carves from --data's train "
        "split with --val-fraction and --seed) or a split file of --val-data",
    )
    val_fraction: float | None = option(
        None,
        "val-split auto: fraction of the train split carved out (none: the Recovery run's "
        "--val-fraction, else 0.1)",
    )
    head_maps: int = option(200, "train-split depth maps the health head learns from")
    head_per_map: int = option(18, "labelled conditions per map for the head")
    head_steps: int = option(800, "optimizer steps of the health head")
    noise_z: float = option(
        2.0,
        "a route or policy is chosen over the simpler one (the sensor, a fixed policy) only "
        "when it leads on validation by more than this many bootstrap standard errors over "
        "the validation images (0: any lead)",
    )
    out: str | None = out_field("output folder (router.json, fit.json, config.yaml)")
    force: bool = force_field()

    def check(self) -> None:
        from geomprompt import checks as c

        super().check()
        c.in_range(self, 0, 1, "val_fraction", open_low=True)
        c.at_least(self, 1, "head_maps", "head_per_map", "head_steps")
        c.at_least(self, 0, "noise_z")


@dataclass
class StreamEvalConfig(RoutingOptions):
    """``geomprompt stream-eval``: the mixed-failure stream over a split; mIoU of always-sensor,
    always-Recovery, always-GeomPrompt, auto and the oracle, the routing and health confusion
    matrices, and the health check's cost next to GeomPrompt's."""

    data: str | None = data_field(
        required=False, help="dataset folder in the SUN RGB-D / NYUv2 layout (none: --sequences)"
    )
    sequences: str | None = option(
        None,
        "a folder written by `geomprompt synth --sequences`: evaluate on its sequences' own "
        "depth failures, per kind, frame by frame vs with the video hysteresis",
        metavar="DIR",
    )
    split: str = option("test", "split file to stream")
    router: str | None = option(
        None, "router folder or router.json from `geomprompt fit-router` (none: default rules)"
    )
    latency: bool = option(
        True, "time the health check and GeomPrompt at --latency-size (not with --sequences)"
    )
    latency_size: str = option("480x640", "frame size (HxW) of the latency measurement")
    figure: bool = option(True, "draw stream.png (per-frame route and mIoU; not with --sequences)")
    out: str | None = out_field("output folder (stream.json, stream.md, stream.png, config.yaml)")
    force: bool = force_field()

    def check(self) -> None:
        from geomprompt import checks as c

        super().check()
        c.hw(self, "latency_size")
        if self.sequences is None and self.data is None:
            raise ValueError("--data is required (a dataset folder), or --sequences DIR")
        if self.sequences is not None and self.data is not None:
            raise ValueError(
                "--data and --sequences: give one (the --sequences folder is the dataset)"
            )
