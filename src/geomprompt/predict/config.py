"""The config of ``geomprompt predict``: its flags, its YAML keys and ``OUT/config.yaml``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from geomprompt.config import (
    RECORDED,
    device_field,
    option,
    out_field,
    precision_field,
    prompt_checkpoint_field,
    recovery_checkpoint_field,
    seed_field,
    segmenter_checkpoint_field,
    segmenter_field,
)

__all__ = ["PredictConfig"]


@dataclass
class PredictConfig:
    """``geomprompt predict INPUT ...``: segment images, folders of images and videos."""

    inputs: list[str] = option(
        [],
        "images, folders of images, video files or robot recordings (.bag, .mcap, .db3, ROS 2 "
        "bag folders), or realsense: a live RealSense camera (positional: predict A B ...)",
        positional=True,
        metavar="INPUT",
    )
    segmenter: str | None = segmenter_field(help=RECORDED)
    segmenter_checkpoint: str | None = segmenter_checkpoint_field(required=True)
    prompt_checkpoint: str | None = prompt_checkpoint_field(
        help="GeomPrompt checkpoint: segments the inputs given without depth"
    )
    recovery_checkpoint: str | None = recovery_checkpoint_field(
        help="GeomPrompt-Recovery checkpoint: repairs the --depth maps"
    )
    camera: int | None = option(
        None, "an OpenCV camera index: segment its colour frames live, from RGB (GeomPrompt)"
    )
    realsense_device: str | None = option(
        None,
        "predict realsense: the camera's serial number, or a recording librealsense wrote "
        "(.bag, .db3) played back through librealsense as a camera (none: the first camera)",
    )
    depth: list[str] | None = option(
        None, "one depth per INPUT: a depth image, or a folder matched by file name"
    )
    trust_depth: bool = option(False, "feed --depth to the segmenter as it is (no Recovery)")
    route: str | None = option(
        None,
        "auto: judge each frame's depth and route it to the sensor depth, Recovery or "
        "GeomPrompt (docs/routing.md); sensor, recovery or geomprompt: that route for every "
        "frame; none: from the checkpoints and flags given",
        choices=("auto", "sensor", "recovery", "geomprompt"),
    )
    router: str | None = option(
        None,
        "--route auto: the folder (or router.json) of `geomprompt fit-router` (none: "
        "default rules)",
    )
    strict: bool = option(False, "error when a depth map's size differs from its image")
    color_topic: str | None = option(
        None, "recording: the colour image topic (none: the one colour topic it has)"
    )
    depth_topic: str | None = option(
        None, "recording: the depth image topic (none: the one depth topic it has)"
    )
    camera_info_topic: str | None = option(
        None, "recording: the CameraInfo topic (none: the one next to the colour topic)"
    )
    max_dt: float | None = option(
        None,
        "recording: seconds a depth stamp may differ from its colour frame's, at most 1 (none: "
        "half the colour period); a frame without depth within it has missing depth",
    )
    stamps: str | None = option(
        None,
        "recording: the frames' times: header (the header stamps), sensor (the camera's own "
        "timestamps, from librealsense's frame metadata) or receive (when logged); none: sensor "
        "for librealsense's recordings, else header",
        choices=("header", "sensor", "receive"),
    )
    depth_scale: float | None = option(
        None,
        "metres per stored depth unit, for recordings and 16-bit depth files (none: 16-bit "
        "millimetres, float metres)",
    )
    depth_format: str | None = option(
        None,
        "how --depth files store depth: mm (16-bit millimetres), m (float metres), tum (16-bit, "
        "5000 per metre), sunrgbd-raw (millimetres, bits rotated right by 3), nyu-raw (Kinect "
        "disparity PGM), redwood (16-bit millimetres), minmax8 (8-bit, already encoded); none: "
        "8-bit as stored, 16-bit millimetres, float metres (docs/recordings.md)",
        choices=("mm", "m", "tum", "sunrgbd-raw", "nyu-raw", "redwood", "minmax8"),
    )
    depth_encoding: str | None = option(
        None,
        "how metric depth becomes the segmenter's depth (none: what the segmenter checkpoint "
        "records, else minmax8: 8-bit per-image min-max, near = 0)",
        choices=("minmax8",),
    )
    rerun: str | None = option(None, "recording: also write a Rerun recording FILE.rrd")
    realsense_bag: str | None = option(
        None,
        "recording: also write FILE.bag in the RealSense layout (the colour, the paired depth "
        "and the overlay as streams), which librealsense plays back (rs.pipeline, RealSense "
        "Viewer)",
    )
    force: bool = option(
        False,
        "replace the outputs an earlier run left at --out, --rerun and --realsense-bag (never an input)",
    )
    resume: bool = option(
        False,
        "recording: continue a run that was killed, from the last frame its output holds "
        "(the same INPUT, --out and settings)",
    )
    every: int = option(1, "video: process every N-th frame")
    max_frames: int | None = option(None, "video: stop after N frames (none: all)")
    device: str = device_field()
    precision: str = precision_field()
    backend: str = option(
        "torch",
        "torch, or onnxruntime / openvino (CPU): the modules run as exported graphs, same labels",
        choices=("torch", "onnxruntime", "openvino"),
    )
    prompt_graph: str | None = option(
        None,
        "with --backend onnxruntime/openvino: a graph run as GeomPrompt instead of the exported "
        "module (e.g. the INT8 .xml of geomprompt export --format openvino --quantize int8)",
    )
    seed: int = seed_field(
        "DFormer's NMF bases: drawn per image after the torch seed eval uses for --seed, as in "
        "eval and export (0: the authors')"
    )
    out: str | None = out_field(
        "output folder (per-input files, predictions.json, config.yaml); for one recording also "
        "FILE.mcap: labels, overlay and route as a ROS 2 recording"
    )

    def _all_recordings(self) -> bool:
        """Every input is a robot recording (which carries its own depth)."""
        from geomprompt.recordings.bag import is_recording

        return bool(self.inputs) and all(
            p == "realsense" or is_recording(Path(p)) for p in self.inputs
        )

    def _check_extras(self) -> None:
        """The optional packages the flags need, before any work (the one-line error names the
        extra)."""
        from geomprompt.extras import BACKEND_PACKAGES, require, require_all

        require_all(BACKEND_PACKAGES.get(self.backend, ()), f"--backend {self.backend}")
        if self.rerun is not None:
            require("rerun", "--rerun")

    def check(self) -> None:
        """Ranges of the settings (see :func:`geomprompt.config.check_config`)."""
        from geomprompt import checks as c

        if not self.inputs and self.camera is None:
            raise ValueError("give at least one INPUT (or --camera N for a live camera)")
        c.at_least(self, 1, "every", "max_frames")
        c.at_least(self, 0, "camera")
        if self.realsense_device is not None and "realsense" not in self.inputs:
            raise ValueError("--realsense-device is read by predict realsense: add the INPUT "
                             "realsense")  # fmt: skip
        c.at_least(self, 0, "seed")
        for name in ("max_dt", "depth_scale"):
            value = getattr(self, name)
            if value is not None and not 0 < value < float("inf"):
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a positive number, got {value}"
                )
        if self.rerun is not None and not str(self.rerun).endswith(".rrd"):
            raise ValueError(f"--rerun {self.rerun}: give a file name ending in .rrd")
        if self.realsense_bag is not None and not str(self.realsense_bag).endswith(".bag"):
            raise ValueError(
                f"--realsense-bag {self.realsense_bag}: give a file name ending in .bag"
            )
        if self.prompt_graph is not None and self.backend == "torch":
            raise ValueError("--prompt-graph needs --backend onnxruntime or openvino")
        self._check_extras()
        if self.route is not None:
            from geomprompt.routing.inference import check_route

            check_route(self.route, self.prompt_checkpoint is not None,
                        self.recovery_checkpoint is not None)  # fmt: skip
            if self.route == "sensor" and not self.depth and not self._all_recordings():
                raise ValueError("--route sensor feeds the depth as it is: add --depth")
        if self.depth_format is not None and self.depth_scale is not None:
            raise ValueError(
                f"--depth-format {self.depth_format} fixes the unit of the depth files: drop "
                "--depth-scale (it is for files and recordings in other units)"
            )
        if self.router is not None and self.route != "auto":
            raise ValueError("--router is read by --route auto only: add --route auto")
