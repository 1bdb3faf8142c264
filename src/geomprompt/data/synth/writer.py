"""Write a synthetic dataset in the SUN RGB-D layout that :class:`RGBDDataset` reads.

Layout written under ``out_dir``::

    RGB/<name>.jpg      sRGB, JPEG quality 95
    Depth/<name>.png    8-bit grey, min-max normalised per image over the valid pixels,
                        near = 0 (black), 0 also where a depth sensor would return nothing
                        (:mod:`.sensor`: range limits, depth edges, glass, shiny and dark
                        surfaces)
    labels/<name>.png   8-bit grey, 0 = unlabelled, 1..K = the classes in classes.txt
    train.txt, test.txt lines "RGB/<name>.jpg"
    classes.txt         the K class names, one per line, in label order

Image ``i`` of split ``s`` is drawn from ``SeedSequence([seed, split_id(s), i])`` alone, so the
output does not depend on the number of workers or on which other images are generated.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from geomprompt.data.synth.render import Frame, depth_to_uint8, render_random
from geomprompt.data.synth.scene import SYNTH_CLASSES

#: Numeric split ids mixed into the per-image seed.
SPLIT_IDS: dict[str, int] = {"train": 0, "test": 1}
#: What a dataset folder written here holds (``config.yaml`` comes from ``geomprompt synth``).
DATASET_ENTRIES: tuple[str, ...] = (
    "RGB",
    "Depth",
    "labels",
    "train.txt",
    "test.txt",
    "classes.txt",
    "config.yaml",
)


def image_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The generator that draws image ``index`` of ``split`` (``"train"`` or ``"test"``)."""
    if split not in SPLIT_IDS:
        raise ValueError(f"split must be one of {sorted(SPLIT_IDS)}, got {split!r}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_IDS[split], int(index)]))


def render_item(
    seed: int, split: str, index: int, size: tuple[int, int] = (96, 128), holes: bool = False
) -> Frame:
    """Render image ``index`` of ``split`` exactly as :func:`generate_dataset` writes it
    (before JPEG compression and depth quantisation; ``holes``: with a sensor's holes)."""
    h, w = size
    return render_random(image_rng(seed, split, index), h, w, holes)


def item_name(split: str, index: int) -> str:
    return f"{split}_{index:06d}"


def _write_item(job: tuple[str, int, str, int, tuple[int, int], bool]) -> str:
    out, seed, split, index, size, holes = job
    root = Path(out)
    frame = render_item(seed, split, index, size, holes)
    name = item_name(split, index)
    _imwrite(root / "RGB" / f"{name}.jpg", frame.rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    png = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    _imwrite(root / "Depth" / f"{name}.png", depth_to_uint8(frame.sensor_depth), png)
    _imwrite(root / "labels" / f"{name}.png", frame.label, png)
    return name


def _imwrite(path: Path, image: np.ndarray, params: list[int]) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(image), params):
        raise OSError(f"could not write {path} (is the folder writable and the disk not full?)")


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (height, width), got {size!r}") from None
    if h < 16 or w < 16:
        raise ValueError(f"size must be at least 16x16 pixels, got {h}x{w}")
    return h, w


def prepare_dataset_dir(out_dir: str | os.PathLike, force: bool = False) -> Path:
    """Check that ``out_dir`` may receive a new dataset, before anything is rendered.

    A missing or empty folder is fine. A folder that already holds files is refused unless
    ``force``; with ``force`` the entries of a previous dataset (:data:`DATASET_ENTRIES`) are
    deleted first, so no stale image of a larger earlier run stays behind (other files are
    left alone).

    Raises:
        ValueError: ``out_dir`` (or a folder above it) is a file.
        FileExistsError: ``out_dir`` is not empty and ``force`` is off.
    """
    root = Path(out_dir)
    for candidate in (root, *root.parents):
        if candidate.exists():
            if not candidate.is_dir():
                where = "is a file" if candidate == root else f"is under the file {candidate}"
                raise ValueError(f"--out {root} {where}; expected a new or empty folder")
            break
    if not root.is_dir():
        return root
    present = sorted(p.name for p in root.iterdir())
    if not present:
        return root
    ours = [n for n in DATASET_ENTRIES if n in present]
    if not force:
        shown = ", ".join(ours or present[:4]) + (", ..." if not ours and len(present) > 4 else "")
        what = "a dataset" if ours else f"{len(present)} other file(s)"
        raise FileExistsError(
            f"--out {root} already holds {what} ({shown}); pass --force to replace it (its "
            "RGB/, Depth/, labels/ and split files are deleted first), or choose a new --out"
        )
    for name in ours:
        target = root / name
        if target.is_dir():
            shutil.rmtree(target)
        else:
            target.unlink()
    return root


def generate_dataset(
    out_dir: str | os.PathLike,
    n_train: int,
    n_test: int,
    size: tuple[int, int] = (96, 128),
    seed: int = 0,
    workers: int = 1,
    sensor_holes: bool = False,
) -> Path:
    """Render ``n_train`` + ``n_test`` procedural rooms into ``out_dir`` (SUN RGB-D layout).

    Existing files of the same names are overwritten; the split files list exactly the images
    of this run (``geomprompt synth`` first checks the folder with :func:`prepare_dataset_dir`).

    Args:
        out_dir: output folder (created if missing).
        n_train: number of training images.
        n_test: number of test images.
        size: ``(height, width)`` in pixels.
        seed: base seed; the same seed gives byte-identical images.
        workers: processes to render with (1 = in this process).
        sensor_holes: the depth with the holes a depth sensor leaves in clean depth (range
            limits, the far side of depth edges, glass, dark and shiny surfaces:
            :func:`~geomprompt.data.synth.sensor.sensor_holes`); off: perfect depth.

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    if n_train < 0 or n_test < 0 or n_train + n_test == 0:
        raise ValueError(
            f"need n_train, n_test >= 0 and at least one image, got {n_train}, {n_test}"
        )
    if int(seed) < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    size = _check_size(size)
    root = Path(out_dir)
    for sub in ("RGB", "Depth", "labels"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    holes = bool(sensor_holes)
    jobs = [(str(root), seed, "train", i, size, holes) for i in range(n_train)]
    jobs += [(str(root), seed, "test", i, size, holes) for i in range(n_test)]
    if workers == 1:
        names = [_write_item(j) for j in jobs]
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            names = list(pool.map(_write_item, jobs, chunksize=max(1, len(jobs) // (8 * workers))))
    for split in ("train", "test"):
        lines = [f"RGB/{name}.jpg\n" for name in names if name.startswith(split + "_")]
        (root / f"{split}.txt").write_text("".join(lines))
    (root / "classes.txt").write_text("".join(f"{c}\n" for c in SYNTH_CLASSES))
    return root
