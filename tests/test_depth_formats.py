"""Depth formats by name (:mod:`geomprompt.depth_formats`): files written here from known metres
decode back within 1 mm; the real sensor frames of tests/fixtures/real_rgbd decode to their
datasets' ranges; depth unlike an indoor sensor's is warned per file, naming the fitting format."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

import geomprompt as gp
from geomprompt import checks
from geomprompt.cli import main
from geomprompt.depth_formats import FORMATS, decode_format
from geomprompt.predict.io import read_depth, read_depth_m
from helpers import write_tiny_checkpoints

REAL = Path(__file__).parent / "fixtures" / "real_rgbd"
H, W = 24, 32


def _metres(seed: int = 0) -> np.ndarray:
    """Indoor depth 0.5..7.5 m at 0.1 mm steps, with a few holes (NaN)."""
    rng = np.random.default_rng(seed)
    m = np.round(rng.uniform(0.5, 7.5, (H, W)), 4).astype(np.float32)
    m[rng.random((H, W)) < 0.1] = np.nan
    return m


def _pgm(path: Path, v: np.ndarray, byteorder: str) -> Path:
    h, w = v.shape
    path.write_bytes(f"P5 {w} {h} 65535\n".encode() + v.astype(f"{byteorder}u2").tobytes())
    return path


def _write(fmt: str, metres: np.ndarray, folder: Path) -> tuple[Path, np.ndarray]:
    """A file of ``fmt`` holding ``metres``; the metres it holds (NYU disparity is integer, so
    its metres are those of the nearest disparity step)."""
    ok = np.isfinite(metres)
    mm = np.where(ok, np.round(np.nan_to_num(metres) * 1000), 0).astype(np.uint16)
    path = folder / f"{fmt}.png"
    if fmt in ("mm", "redwood"):
        assert cv2.imwrite(str(path), mm)
    elif fmt == "tum":
        v = np.where(ok, np.round(np.nan_to_num(metres) * 5000), 0).astype(np.uint16)
        assert cv2.imwrite(str(path), v)
    elif fmt == "sunrgbd-raw":
        assert cv2.imwrite(str(path), (mm << 3) | (mm >> 13))  # rotated left: the file's bits
    elif fmt == "m":
        path = folder / "m.tiff"
        assert cv2.imwrite(str(path), np.where(ok, metres, 0).astype(np.float32))
    elif fmt == "nyu-raw":
        raw = np.where(ok, np.round(1092.5 - 351.3 / np.nan_to_num(metres, nan=1.0)), 2047)
        raw = raw.astype(np.uint16)
        metres = np.where(raw == 2047, np.nan, 351.3 / (1092.5 - raw.astype(np.float64)))
        path = _pgm(folder / "nyu.pgm", raw, "<")  # little-endian, as the NYU raw files are
    return path, metres.astype(np.float32)


@pytest.mark.parametrize("fmt", [f for f in FORMATS if f != "minmax8"])
def test_each_format_reads_back_the_metres_written_within_1mm(fmt, tmp_path):
    written = _metres()
    path, held = _write(fmt, written, tmp_path)
    back = gp.read_depth_m(path, depth_format=fmt)
    assert back.dtype == np.float32 and back.shape == (H, W)
    np.testing.assert_array_equal(np.isnan(back), np.isnan(held))  # holes stay holes
    assert np.nanmax(np.abs(back - held)) < 1e-3
    if fmt != "nyu-raw":  # the other formats hold the metres written, to their resolution
        assert np.nanmax(np.abs(back - written)) < 1e-3
    # the segmenter's depth is the encoding of those metres
    np.testing.assert_array_equal(read_depth(path, depth_format=fmt), gp.encode_depth(back))


def test_nyu_raw_reads_either_byte_order_and_refuses_other_files(tmp_path):
    raw = np.array([[600, 800, 1000, 2047]], np.uint16).repeat(4, 0)
    want = np.where(raw == 2047, np.nan, 351.3 / (1092.5 - raw))
    for order in "<>":
        back = read_depth_m(_pgm(tmp_path / f"n{order == '<'}.pgm", raw, order), "nyu-raw")
        np.testing.assert_allclose(back, want, atol=1e-4)
    with pytest.raises(ValueError, match="above 2047 in either byte order"):
        decode_format(np.full((4, 4), 0x1234, np.uint16), "nyu-raw")


def test_unit_of_the_file_is_checked_against_the_format(tmp_path):
    u8 = tmp_path / "u8.png"
    assert cv2.imwrite(str(u8), np.full((H, W), 100, np.uint8))
    with pytest.raises(ValueError, match=r"u8.png is 8-bit.*--depth-format minmax8"):
        read_depth(u8, depth_format="tum")
    assert read_depth(u8, depth_format="minmax8").max() == 100  # fed as stored
    path, _ = _write("mm", _metres(), tmp_path)
    with pytest.raises(ValueError, match=r"mm.png is uint16 depth, but minmax8 is 8-bit"):
        read_depth(path, depth_format="minmax8")
    with pytest.raises(ValueError, match="stores float metres"):
        read_depth_m(path, depth_format="m")
    with pytest.raises(ValueError, match="not known: choose one of mm, m, tum"):
        read_depth_m(path, depth_format="kinect")


def test_real_sensor_frames_decode_to_their_datasets_ranges():
    """The datasets' decoded ranges and hole shares (full frames: TUM 1.46-9.33 m, 19.2%;
    SUN 1.06-9.87 m, 18.2%; NYU 1.39-6.69 m, 7.2%), on every 4th pixel."""
    for name, fmt, (lo, hi), holes in [
        ("TUM_depth.png", "tum", (1.46, 9.34), 0.192),
        ("SUN_depth.png", "sunrgbd-raw", (1.05, 9.88), 0.182),
        ("NYU_depth.pgm", "nyu-raw", (1.38, 6.70), 0.072),
    ]:
        m = read_depth_m(REAL / name, fmt)
        v = m[np.isfinite(m)]
        assert lo <= v.min() and v.max() <= hi and 1.8 < np.median(v) < 4.0, name
        assert abs(np.isnan(m).mean() - holes) < 0.02, name


def test_implausible_depth_warned_per_file_naming_the_fitting_format():
    checks.begin_command(None)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        for name in ("TUM_depth.png", "SUN_depth.png", "NYU_depth.pgm"):
            read_depth(REAL / name)  # no format: 16-bit read as millimetres
        for name, fmt in [("TUM_depth.png", "tum"), ("NYU_depth.pgm", "nyu-raw")]:
            read_depth(REAL / name, depth_format=fmt)  # the right format: nothing to say
    text = [str(w.message) for w in said if "indoor RGB-D sensor" in str(w.message)]
    assert len(text) == 3, text
    assert "TUM_depth.png read as mm" in text[0] and text[0].endswith("--depth-format tum")
    assert "sunrgbd-raw" in text[1] and "NYU_depth.pgm" in text[2] and "nyu-raw" in text[2]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return write_tiny_checkpoints(tmp_path_factory.mktemp("formats") / "ckpt")


def test_pipeline_takes_metres_and_the_nan_error_points_there(ckpt):
    pipe = gp.Pipeline.from_checkpoints(segmenter_checkpoint=ckpt / "seg",
                                        prompt_checkpoint=ckpt / "prompt", trust_depth=True,
                                        device="cpu")  # fmt: skip
    rgb = np.random.default_rng(0).integers(0, 255, (H * 2, W * 2, 3), dtype=np.uint8)
    metres = np.kron(_metres(), np.ones((2, 2), np.float32))
    with pytest.raises(ValueError, match=r"depth_m=metres"):
        pipe(rgb, metres)
    fed = pipe(rgb, depth_m=metres).prompt
    np.testing.assert_array_equal(fed, gp.encode_depth(metres))
    with pytest.raises(ValueError, match="pass metric depth as pipe"):
        pipe(rgb, np.nan_to_num(metres))  # metres with holes filled, on the 8-bit scale
    with pytest.warns(UserWarning, match="pass depth_m="):
        pipe(rgb, np.round(np.nan_to_num(metres)))  # whole metres: nearly black on that scale
    with pytest.raises(ValueError, match="depth_m must be float metres"):
        pipe(rgb, depth_m=np.nan_to_num(metres * 1000).astype(np.uint16))


def test_predict_folder_depth_format_and_pgm_ppm_inputs(ckpt, tmp_path, capsys):
    """``.ppm`` colour and ``.pgm`` depth in folders; every file's range said per file."""
    rgb_dir, depth_dir = tmp_path / "rgb", tmp_path / "depth"
    rgb_dir.mkdir(), depth_dir.mkdir()
    for i in range(2):
        rgb = np.random.default_rng(i).integers(0, 255, (H * 2, W * 2, 3), dtype=np.uint8)
        assert cv2.imwrite(str(rgb_dir / f"f{i}.ppm"), rgb)
        _write("nyu-raw", np.kron(_metres(i), np.ones((2, 2))), depth_dir)[0].rename(
            depth_dir / f"f{i}.pgm"
        )
    flags = ["predict", str(rgb_dir), "--depth", str(depth_dir), "--segmenter", "dformer_tiny",
             "--segmenter-checkpoint",
             str(ckpt / "seg"), "--prompt-checkpoint", str(ckpt / "prompt"), "--trust-depth",
             "--device", "cpu"]  # fmt: skip
    assert main([*flags, "--out", str(tmp_path / "a")]) == 0
    said = [ln for ln in capsys.readouterr().err.splitlines() if "indoor RGB-D" in ln]
    assert len(said) == 2  # read as millimetres (big-endian PGM values): each file warned
    for i, line in enumerate(said):
        assert f"f{i}.pgm read as mm" in line and line.endswith("nyu-raw"), line
    assert main([*flags, "--depth-format", "nyu-raw", "--out", str(tmp_path / "b")]) == 0
    assert "indoor RGB-D sensor" not in capsys.readouterr().err
    want = read_depth(depth_dir / "f1.pgm", depth_format="nyu-raw")
    fed = cv2.imread(str(tmp_path / "b" / "rgb" / "f1_prompt.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(fed, want)
    assert main([*flags, "--depth-format", "tum", "--depth-scale", "0.001",
                 "--out", str(tmp_path / "c")]) == 2  # fmt: skip
    assert "drop --depth-scale" in capsys.readouterr().err


def test_app_upload_reads_the_depth_format_named(tmp_path):
    from geomprompt.app.inputs import upload_frame

    rgb = np.random.default_rng(0).integers(0, 255, (H * 2, W * 2, 3), dtype=np.uint8)
    assert cv2.imwrite(str(tmp_path / "c.png"), rgb)
    metres = np.kron(_metres(), np.ones((2, 2), np.float32))
    path, _ = _write("sunrgbd-raw", metres, tmp_path)
    as_mm = upload_frame(tmp_path / "c.png", path)
    said = [n for n in as_mm.notes if "indoor RGB-D sensor" in n]  # read as mm: what fits
    assert len(said) == 1 and said[0].endswith("sunrgbd-raw"), as_mm.notes
    frame = upload_frame(tmp_path / "c.png", path, "sunrgbd-raw")
    want = gp.encode_depth(read_depth_m(path, "sunrgbd-raw"))
    np.testing.assert_array_equal(frame.depth, want)
    assert not np.array_equal(as_mm.depth, want)
    assert not any("indoor RGB-D sensor" in n for n in frame.notes)


def test_depth_format_without_depth_files_is_refused(ckpt, tmp_path, capsys):
    rgb = tmp_path / "c.png"
    assert cv2.imwrite(str(rgb), np.zeros((H * 2, W * 2, 3), np.uint8))
    argv = ["predict", str(rgb), "--segmenter", "dformer_tiny", "--segmenter-checkpoint",
            str(ckpt / "seg"), "--prompt-checkpoint", str(ckpt / "prompt"), "--depth-format",
            "tum", "--out", str(tmp_path / "o")]  # fmt: skip
    assert main(argv) == 2
    assert "names how --depth files store depth: add --depth" in capsys.readouterr().err
