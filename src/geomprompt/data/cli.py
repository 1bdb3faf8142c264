"""``geomprompt synth``: write a procedural RGB-D scene dataset in the SUN RGB-D layout."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from geomprompt.config import (
    add_config_arguments,
    config_from_args,
    option,
    out_field,
    own_output,
    seed_field,
    write_config,
)


@dataclass
class SynthConfig:
    """``geomprompt synth``: procedural indoor rooms (RGB, depth, labels) in the SUN RGB-D layout."""

    out: str | None = out_field(
        "folder to write (RGB/, Depth/, labels/, train.txt, test.txt, config.yaml)"
    )
    train: int = option(400, "training images")
    test: int = option(100, "test images")
    size: str = option("96x128", "image size HxW")
    seed: int = seed_field("seed (the dataset is a function of it)")
    jobs: int = option(1, "generator processes")
    force: bool = option(
        False, "replace a dataset already in --out (its RGB/, Depth/, labels/, split files)"
    )
    sequences: int | None = option(
        None,
        "render N camera paths through rooms instead of single images, with depth failures on "
        "the stream (--train/--test unused; adds DepthMetric/, DepthSensor/, sequences.json)",
        metavar="N",
    )
    frames: int = option(60, "frames per sequence (with --sequences)")
    fps: float = option(10.0, "frame rate of the sequences' time stamps (with --sequences)")
    bag_layout: str = option(
        "ros",
        "the topics of each sequence's ROS 1 recordings/<name>.bag (with --sequences): ros "
        "(/camera/color/image_raw, ...) or realsense (the layout librealsense records and plays "
        "back: rs.pipeline, RealSense Viewer)",
        choices=("ros", "realsense"),
    )
    sensor_holes: bool = option(
        False,
        "images: clean depth with the holes a depth sensor leaves (range limits, the far side "
        "of depth edges, glass, dark and shiny surfaces); off: perfect depth",
    )

    def check(self) -> None:
        """Ranges of the settings (see :func:`geomprompt.config.check_config`)."""
        from geomprompt.utils import parse_hw

        for name, low in (("train", 0), ("test", 0), ("seed", 0), ("jobs", 1)):
            if getattr(self, name) < low:
                raise ValueError(f"--{name} {getattr(self, name)}: expected a value >= {low}")
        if self.sequences is None and self.train + self.test == 0:
            raise ValueError("--train 0 --test 0: expected at least one image")
        try:
            h, w = parse_hw(self.size)
        except ValueError as err:
            raise ValueError(f"--size: {err}") from None
        if min(h, w) < 16:
            raise ValueError(f"--size {self.size}: expected at least 16x16 (HxW)")
        if self.sequences is not None:
            self.sequence_options().check()

    def sequence_options(self):
        """The :class:`~geomprompt.data.synth.sequences.SequenceOptions` of ``--sequences``."""
        from geomprompt.data.synth.sequences import SequenceOptions
        from geomprompt.utils import parse_hw

        return SequenceOptions(
            int(self.sequences or 0), self.frames, parse_hw(self.size), self.seed, self.fps
        )


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, SynthConfig)


#: Memory the generator holds per pixel of one image (measured: about 115 bytes at 960x1280).
_BYTES_PER_PIXEL = 150


def _available_memory() -> int:
    """Bytes of memory available now (``MemAvailable``), else the physical memory."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import os

    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _check_memory(cfg: SynthConfig) -> None:
    """``--size`` (times ``--jobs``) fits in memory: else an error with the estimate, before
    anything is written."""
    from geomprompt.utils import parse_hw

    h, w = parse_hw(cfg.size)
    need = h * w * _BYTES_PER_PIXEL * cfg.jobs
    have = _available_memory()
    if need > have:
        raise ValueError(
            f"--size {cfg.size}: generating {cfg.jobs} image(s) at a time needs about "
            f"{need / 2**30:.3g} GiB of memory, but {have / 2**30:.3g} GiB are available: choose "
            "a smaller --size (or fewer --jobs)"
        )


#: Bytes written per pixel of one image (measured at 96x128: about 1 for a dataset, 11 for a
#: sequence frame with its ROS 1 and ROS 2 recordings), with room to spare.
_DISK_BYTES_PER_PIXEL = {"images": 2, "sequences": 14}
#: Memory held per sequence frame: every frame's record is kept until ``sequences.json``.
_BYTES_PER_FRAME = 2048


def _check_size(cfg: SynthConfig) -> None:
    """What ``cfg`` writes fits the free disk at ``--out`` (and the sequences' frame records
    the memory): else an error with the estimate, before anything is written."""
    import shutil

    from geomprompt.utils import parse_hw

    h, w = parse_hw(cfg.size)
    seqs = cfg.sequences is not None
    images = int(cfg.sequences or 0) * cfg.frames if seqs else cfg.train + cfg.test
    need = images * h * w * _DISK_BYTES_PER_PIXEL["sequences" if seqs else "images"]
    where = next(p for p in (Path(cfg.out).absolute(), *Path(cfg.out).absolute().parents)
                 if p.exists())  # fmt: skip
    free = shutil.disk_usage(where).free
    what = (f"--sequences {cfg.sequences} --frames {cfg.frames}" if seqs else
            f"--train {cfg.train} --test {cfg.test}")  # fmt: skip
    if need > free:
        raise ValueError(
            f"{what} at --size {cfg.size}: {images} images need about {need / 2**30:.3g} GiB "
            f"of disk, but {where} has {free / 2**30:.3g} GiB free: ask for fewer or smaller "
            "images, or another --out"
        )
    memory = images * _BYTES_PER_FRAME if seqs else 0
    if memory > _available_memory():
        raise ValueError(
            f"{what}: the records of the {images} frames (sequences.json) need about "
            f"{memory / 2**30:.3g} GiB of memory, but {_available_memory() / 2**30:.3g} GiB are "
            "available: ask for fewer sequences or frames"
        )


def _write_recordings(root: Path, layout: str) -> None:
    """Each sequence also as a ROS 1 bag (topics in ``layout``) and a ROS 2 MCAP under
    ``root/recordings`` (needs the [robot] extra; without it the folder is written and a line
    says how to get the bags)."""
    from geomprompt.extras import MissingExtraError
    from geomprompt.recordings.export import write_sequence_recordings

    try:
        write_sequence_recordings(root, layout=layout)
    except MissingExtraError as err:
        print(f"note: the sequences were not written as ROS bags: {err}", file=sys.stderr)


def synth(cfg: SynthConfig) -> Path:
    """Write the scenes ``cfg`` describes (and its ``config.yaml``); returns the folder."""
    from geomprompt.data.synth import generate_dataset
    from geomprompt.data.synth.writer import prepare_dataset_dir
    from geomprompt.utils import parse_hw

    own_output(cfg)  # what the command line checked, for library calls too
    _check_memory(cfg)
    _check_size(cfg)
    if cfg.sequences is not None:
        from geomprompt.data.synth.sequences import generate_sequences, prepare_sequences_dir

        prepare_sequences_dir(cfg.out, cfg.force)
        out = generate_sequences(cfg.out, cfg.sequence_options(), workers=cfg.jobs)
        _write_recordings(out, cfg.bag_layout)
        write_config(cfg, out / "config.yaml")
        return out
    prepare_dataset_dir(cfg.out, cfg.force)
    out = generate_dataset(cfg.out, cfg.train, cfg.test, size=parse_hw(cfg.size), seed=cfg.seed,
                           workers=cfg.jobs, sensor_holes=cfg.sensor_holes)  # fmt: skip
    write_config(cfg, out / "config.yaml")
    return out


def _run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args, SynthConfig)
    out = synth(cfg)
    if cfg.sequences is not None:
        from geomprompt.data.synth.sequences import n_test_sequences

        n_test = n_test_sequences(cfg.sequences)
        print(
            f"wrote {cfg.sequences} sequences of {cfg.frames} frames ({cfg.sequences - n_test} "
            f"train, {n_test} test) to {out}"
        )
        return 0
    print(f"wrote {cfg.train} train + {cfg.test} test scenes to {out}")
    return 0


COMMANDS = {"synth": ("write procedural indoor RGB-D scenes in the SUN RGB-D layout", _add, _run)}
