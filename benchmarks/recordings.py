"""What reading and writing a robot recording costs per frame, against GeomPrompt's forward,
and whether memory stays flat over a long recording.

Writes a ROS 2 MCAP of ``--frames`` colour (``bgr8``) + depth (``16UC1`` millimetres) frames at
``--size`` into a temporary folder (zstd chunks: the content is a few rendered rooms shifted
frame to frame), then streams it through :class:`~geomprompt.recordings.RecordingReader`
(decode + pair), :func:`~geomprompt.depth_encoding.encode_depth` and
:class:`~geomprompt.recordings.RecordingWriter` (labels + overlay + route per frame), timing
each stage per frame and sampling the process's resident memory. GeomPrompt is the paper's
``geomprompt_vits16`` with random weights (latency does not depend on them), batch 1, fp32.

    nice python benchmarks/recordings.py --frames 3000 --size 480x640
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def write_input(path: Path, frames: int, hw: tuple[int, int]) -> None:
    """A ROS 2 MCAP of ``frames`` colour + depth frames at ``hw``, 30 fps, depth 2 ms late."""
    import cv2
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from geomprompt.data.synth.writer import render_item

    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    small = [render_item(5, "test", i, size=(hw[0] // 4, hw[1] // 4)) for i in range(4)]
    rooms = [(cv2.resize(f.rgb[..., ::-1], hw[::-1]), cv2.resize(f.depth, hw[::-1])) for f in small]
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        cc = writer.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        dc = writer.add_connection(
            "/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", typestore=ts
        )
        for i in range(frames):
            bgr, metres = rooms[(i // 30) % len(rooms)]
            bgr = np.roll(bgr, i % 30, axis=1)
            mm = np.roll((metres * 1000).astype(np.uint16), i % 30, axis=1)
            stamp = 1_700_000_000_000_000_000 + i * 33_333_333
            for conn, arr, enc, s in (
                (cc, bgr, "bgr8", stamp),
                (dc, mm, "16UC1", stamp + 2_000_000),
            ):
                hdr = t["std_msgs/msg/Header"](
                    stamp=t["builtin_interfaces/msg/Time"](sec=s // 10**9, nanosec=s % 10**9),
                    frame_id="cam",
                )
                a = np.ascontiguousarray(arr)
                msg = t["sensor_msgs/msg/Image"](
                    header=hdr, height=hw[0], width=hw[1], encoding=enc, is_bigendian=0,
                    step=a.nbytes // hw[0], data=a.view(np.uint8).reshape(-1),
                )  # fmt: skip
                writer.write(conn, s, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))


def stream(path: Path, out: Path) -> dict[str, float]:
    """Median ms per frame of read (decode + pair), encode, write; RSS after 100 frames and at
    the end."""
    from geomprompt.depth_encoding import encode_depth
    from geomprompt.predict.overlay import colour_overlay
    from geomprompt.recordings import RecordingReader, RecordingWriter

    names = [f"class{i}" for i in range(37)]
    times: dict[str, list[float]] = {"read": [], "encode": [], "write": []}
    rss: list[float] = []
    with RecordingWriter(out, names) as writer:
        frames = iter(RecordingReader(path))
        labels = None
        while True:
            t0 = time.perf_counter()
            f = next(frames, None)
            if f is None:
                break
            t1 = time.perf_counter()
            encode_depth(f.depth_m)
            t2 = time.perf_counter()
            if labels is None:
                labels = (np.arange(f.rgb.shape[0] * f.rgb.shape[1]) % 37).reshape(f.rgb.shape[:2])
                overlay = colour_overlay(f.rgb, labels, names)[:, : f.rgb.shape[1]]
            writer.write(f, labels, overlay, {"route": "sensor", "latency_ms": {"read": 1.0}})
            t3 = time.perf_counter()
            for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
                times[k].append(v * 1e3)
            if len(times["read"]) in (100,) or len(times["read"]) % 500 == 0:
                rss.append(_rss_mb())
    rss.append(_rss_mb())
    out_ms = {k: float(np.median(v)) for k, v in times.items()}
    return {**out_ms, "frames": len(times["read"]), "rss_100": rss[0], "rss_end": rss[-1],
            "rss_max": max(rss)}  # fmt: skip


def geomprompt_ms(hw: tuple[int, int], runs: int) -> float:
    """Median ms of the paper's GeomPrompt (ViT-S/16) forward on one frame, CPU fp32."""
    import torch

    from geomprompt.models import create_model

    model = create_model("geomprompt_vits16").eval()
    x = torch.randn(1, 3, -(-hw[0] // 32) * 32, -(-hw[1] // 32) * 32)
    out = []
    with torch.inference_mode():
        model(x)
        for _ in range(runs):
            t0 = time.perf_counter()
            model(x)
            out.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(out))


def interleaved(path: Path, out: Path, hw: tuple[int, int], rounds: int) -> tuple[float, float]:
    """Median ms of (read + encode + write) per frame and of GeomPrompt's forward, taken in
    turns (one forward, then ten frames) so both see the same load on a shared machine."""
    import torch

    from geomprompt.depth_encoding import encode_depth
    from geomprompt.models import create_model
    from geomprompt.recordings import RecordingReader, RecordingWriter

    model = create_model("geomprompt_vits16").eval()
    x = torch.randn(1, 3, -(-hw[0] // 32) * 32, -(-hw[1] // 32) * 32)
    labels = np.zeros(hw, np.int64)
    io_ms, gp_ms = [], []
    with torch.inference_mode(), RecordingWriter(out, ["a"]) as writer:
        model(x)
        frames = iter(RecordingReader(path))
        for _ in range(rounds):
            t0 = time.perf_counter()
            model(x)
            gp_ms.append((time.perf_counter() - t0) * 1e3)
            for _ in range(10):
                t0 = time.perf_counter()
                f = next(frames)
                encode_depth(f.depth_m)
                writer.write(f, labels, f.rgb, {"route": "sensor"})
                io_ms.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(io_ms)), float(np.median(gp_ms))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=3000, help="frames of the recording (3000)")
    p.add_argument("--size", default="480x640", help="frame size HxW (480x640)")
    p.add_argument("--runs", type=int, default=5, help="timed GeomPrompt forwards (5)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    from geomprompt.utils import parse_hw

    hw = parse_hw(args.size)
    with tempfile.TemporaryDirectory(prefix="gp_rec_bench_") as tmp:
        src = Path(tmp) / "input"
        t0 = time.perf_counter()
        write_input(src, args.frames, hw)
        print(f"wrote a {args.frames}-frame {args.size} recording in {time.perf_counter() - t0:.0f} s "
              f"({sum(f.stat().st_size for f in src.iterdir()) / 2**20:.0f} MiB)")  # fmt: skip
        r = stream(src, Path(tmp) / "out.mcap")
        out_mib = (Path(tmp) / "out.mcap").stat().st_size / 2**20
        io_t, gp_t = interleaved(src, Path(tmp) / "turns.mcap", hw, args.runs)
    gp = geomprompt_ms(hw, args.runs)
    io = r["read"] + r["encode"] + r["write"]
    print(f"\nper {args.size} frame, median of {r['frames']} frames (CPU):")
    print(f"{'stage':<34}{'ms':>9}{'of GeomPrompt':>15}")
    rows = [("read (decode + pair)", r["read"]), ("encode depth (minmax8)", r["encode"]),
            ("write (labels, overlay, route)", r["write"]), ("read + encode + write", io),
            ("GeomPrompt ViT-S/16 forward", gp)]  # fmt: skip
    for name, ms in rows:
        print(f"{name:<34}{ms:>9.2f}{100 * ms / gp:>14.1f}%")
    print(f"\nRSS after 100 frames {r['rss_100']:.0f} MiB, at the end {r['rss_end']:.0f} MiB "
          f"(growth {r['rss_end'] - r['rss_100']:+.0f} MiB, peak {r['rss_max']:.0f} MiB); "
          f"output {out_mib:.0f} MiB")  # fmt: skip
    print(f"in turns ({args.runs} forwards, {10 * args.runs} frames): read + encode + write "
          f"{io_t:.2f} ms, GeomPrompt {gp_t:.2f} ms per frame ({100 * io_t / gp_t:.1f}%)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
