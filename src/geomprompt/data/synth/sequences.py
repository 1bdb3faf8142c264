"""Synthetic RGB-D sequences: a camera moving through a room, with depth failures on the stream.

Each sequence is one sampled room (:func:`~geomprompt.data.synth.layout.sample_scene`, the same
objects in every frame) seen along a smooth camera path (:mod:`.camera_path`), with the depth
states of :mod:`.failures` drawn on its stream. Written under ``out``::

    RGB/<stem>.jpg          colour (JPEG quality 95)
    Depth/<stem>.png        8-bit clean depth, per-image min-max, near = 0: the min-max
                            encoding of DepthMetric/<stem>.png
    labels/<stem>.png       class labels (0 = unlabelled, k = classes.txt line k)
    DepthMetric/<stem>.png  16-bit clean camera-z depth in millimetres (0 = hole)
    DepthSensor/<stem>.png  16-bit millimetres as the sensor streamed it (degraded episodes
                            applied, see failures.sensor_depth_mm); no file for a dropped frame
    train.txt, test.txt     the frames of each split's sequences, "RGB/<stem>.jpg" per line
    classes.txt             the class names
    sequences.json          fps, image size, camera intrinsics, classes, and per sequence its
                            split and frames: stem, stamp_ns, depth state (written last)

``<stem>`` is ``seq<k:03d>_<frame:05d>``. The last ``ceil(N/4)`` sequences are the test split.
A degraded frame's 8-bit depth is ``geomprompt.corrupt(Depth/<stem>.png, kind, severity, seed)``
with the values its record holds. Sequence ``k`` is drawn from ``SeedSequence([seed, 2, k, ...])``
alone (:func:`sequence_rng`): the same seed gives the same files, whatever the number of
processes, and a longer sequence starts with the frames of a shorter one.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

import math
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geomprompt.data.synth.camera_path import Intrinsics, sample_path
from geomprompt.data.synth.failures import draw_depth_states, sensor_depth_mm, streamed_depth_u8
from geomprompt.data.synth.layout import sample_scene
from geomprompt.data.synth.render import depth_to_uint8, render
from geomprompt.data.synth.scene import SYNTH_CLASSES, Scene
from geomprompt.data.synth.writer import _imwrite, prepare_dataset_dir

__all__ = [
    "SEQUENCES_FILE",
    "SEQUENCES_FORMAT",
    "SequenceOptions",
    "generate_sequences",
    "prepare_sequences_dir",
    "n_test_sequences",
]

SEQUENCES_FILE = "sequences.json"
SEQUENCES_FORMAT = "geomprompt-sequences/1"
#: What a sequence folder holds besides a dataset's entries (``recordings/``: bags made from it).
SEQUENCE_ENTRIES = ("DepthMetric", "DepthSensor", SEQUENCES_FILE, "recordings")
#: Header stamp of a sequence's first frame (ns); sequence ``k`` starts ``k`` hours later.
START_NS = 1_700_000_000_000_000_000
FRAME_ID = "camera_color_optical_frame"
_SEQUENCE_KEY = 2  # mixed into the seed (the image splits use 0 and 1)
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]


@dataclass(frozen=True)
class SequenceOptions:
    """What :func:`generate_sequences` renders.

    Attributes:
        sequences: number of sequences (one room each).
        frames: frames per sequence.
        size: ``(height, width)`` in pixels.
        seed: base seed.
        fps: frame rate of the time stamps.
    """

    sequences: int
    frames: int
    size: tuple[int, int] = (96, 128)
    seed: int = 0
    fps: float = 10.0

    def check(self) -> None:
        """One-line errors naming the ``synth`` flag for out-of-range settings."""
        if self.sequences < 1:
            raise ValueError(f"--sequences {self.sequences}: expected at least 1 sequence")
        if self.frames < 2:
            raise ValueError(f"--frames {self.frames}: expected at least 2 frames per sequence")
        if not self.fps > 0:
            raise ValueError(f"--fps {self.fps}: expected a positive frame rate")
        if int(self.seed) < 0:
            raise ValueError(f"--seed {self.seed}: expected a value >= 0")
        if min(self.size) < 16:
            raise ValueError(f"--size {self.size[0]}x{self.size[1]}: expected at least 16x16")


def n_test_sequences(n: int) -> int:
    """How many of ``n`` sequences form the test split (the last ones): ``ceil(n / 4)``."""
    return math.ceil(n / 4)


def sequence_rng(seed: int, index: int, part: int, *more: int) -> np.random.Generator:
    """The generator of one part of sequence ``index``: 0 the room, 1 the camera path, 2 the
    depth states, 3 the exposure, ``(4, i)`` frame ``i``'s sensor noise. Separate streams keep
    each frame independent of the number of frames: a longer sequence starts as a shorter one."""
    key = [int(seed), _SEQUENCE_KEY, int(index), int(part), *map(int, more)]
    return np.random.default_rng(np.random.SeedSequence(key))


class _LockedExposure:
    """The shading generator of one frame: exposure draws (``uniform``) repeat the sequence's own
    every frame, as a camera with locked exposure settings; everything else (sensor noise) comes
    from the frame's generator."""

    def __init__(self, exposure_seed: int, frame: np.random.Generator) -> None:
        self._exposure = np.random.default_rng(exposure_seed)
        self._frame = frame

    def uniform(self, *args: Any, **kwargs: Any) -> Any:
        return self._exposure.uniform(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._frame, name)


def _write_frame(root: Path, stem: str, scene: Scene, shading: Any, state: dict) -> None:
    """Render ``scene`` and write the frame's five (or four, when dropped) files."""
    frame = render(scene, shading, holes=False)  # the sensor's holes: not yet on sequences
    metric = np.clip(np.round(frame.depth * 1000.0), 1, 65535).astype(np.uint16)
    clean = depth_to_uint8(metric.astype(np.float32))
    _imwrite(root / "RGB" / f"{stem}.jpg", frame.rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    _imwrite(root / "Depth" / f"{stem}.png", clean, _PNG)
    _imwrite(root / "labels" / f"{stem}.png", frame.label, _PNG)
    _imwrite(root / "DepthMetric" / f"{stem}.png", metric, _PNG)
    streamed = streamed_depth_u8(clean, state)
    if streamed is None:  # dropped: no depth message
        return
    sensor = metric if streamed is clean else sensor_depth_mm(metric, streamed, state.get("kind"))
    _imwrite(root / "DepthSensor" / f"{stem}.png", sensor, _PNG)


def _write_sequence(job: tuple[str, int, SequenceOptions, str]) -> dict[str, Any]:
    """Render and write sequence ``index``; returns its ``sequences.json`` record."""
    out, index, opts, split = job
    root = Path(out)
    h, w = opts.size
    scene = sample_scene(sequence_rng(opts.seed, index, 0), h, w)
    intrinsics = Intrinsics.for_size(h, w)
    path = sample_path(sequence_rng(opts.seed, index, 1), scene.camera, scene.room, intrinsics)
    states = draw_depth_states(sequence_rng(opts.seed, index, 2), opts.frames)
    exposure_seed = int(sequence_rng(opts.seed, index, 3).integers(0, 2**63))
    name = f"seq{index:03d}"
    start = START_NS + index * 3_600_000_000_000
    frames = []
    for i, state in enumerate(states):
        stem = f"{name}_{i:05d}"
        t = i / opts.fps
        scene.camera = path.at(t)
        shading = _LockedExposure(exposure_seed, sequence_rng(opts.seed, index, 4, i))
        _write_frame(root, stem, scene, shading, state)
        frames.append({"stem": stem, "stamp_ns": start + round(t * 1e9), "depth": state})
    return {"name": name, "split": split, "frame_id": FRAME_ID, "frames": frames}


def prepare_sequences_dir(out_dir: str | os.PathLike, force: bool = False) -> Path:
    """:func:`~geomprompt.data.synth.writer.prepare_dataset_dir`, and with ``force`` also the
    sequence entries of an earlier run (``DepthMetric/``, ``DepthSensor/``,
    ``sequences.json``, ``recordings/``) deleted."""
    root = prepare_dataset_dir(out_dir, force)
    if force and root.is_dir():
        for name in SEQUENCE_ENTRIES:
            target = root / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    return root


def generate_sequences(out_dir: str | os.PathLike, opts: SequenceOptions, workers: int = 1) -> Path:
    """Render ``opts.sequences`` sequences of ``opts.frames`` frames into ``out_dir``.

    See the module docstring for the files; ``sequences.json`` is written last (atomically), so
    a folder without it is an unfinished run. ``geomprompt synth --sequences`` first checks the
    folder with :func:`prepare_sequences_dir`.

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    from geomprompt.utils import write_json

    opts.check()
    if workers < 1:
        raise ValueError(f"--jobs {workers}: expected a value >= 1")
    root = Path(out_dir)
    for sub in ("RGB", "Depth", "labels", "DepthMetric", "DepthSensor"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    n_test = n_test_sequences(opts.sequences)
    splits = ["train"] * (opts.sequences - n_test) + ["test"] * n_test
    jobs = [(str(root), k, opts, splits[k]) for k in range(opts.sequences)]
    if workers == 1:
        records = [_write_sequence(j) for j in jobs]
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            records = list(pool.map(_write_sequence, jobs))
    for split in ("train", "test"):
        lines = [
            f"RGB/{f['stem']}.jpg\n" for r in records if r["split"] == split for f in r["frames"]
        ]
        (root / f"{split}.txt").write_text("".join(lines))
    (root / "classes.txt").write_text("".join(f"{c}\n" for c in SYNTH_CLASSES))
    h, w = opts.size
    meta = {
        "format": SEQUENCES_FORMAT,
        "fps": float(opts.fps),
        "height": h,
        "width": w,
        "camera": asdict(Intrinsics.for_size(h, w)),
        "classes": list(SYNTH_CLASSES),
        "seed": int(opts.seed),
        "sequences": records,
    }
    write_json(root / SEQUENCES_FILE, meta)
    return root
