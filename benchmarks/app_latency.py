"""The web app's update latency: one frame of the explorer at 480x640 (by default).

Serves a finished ``geomprompt demo`` folder's segmenter, GeomPrompt, Recovery and router (as
``geomprompt app --demo DIR`` does) on test frames of the demo enlarged to ``--size``, and times
:func:`geomprompt.app.views.explore_view` (what the page calls on every change) in three cases:

* ``new frame``: a frame seen for the first time (the router, the routes it needs, GeomPrompt);
* ``setting change``: another corruption or severity of a frame already shown (GeomPrompt,
  which reads no depth, comes from the cache);
* ``same setting``: a setting computed before (the cache of settings).

A new setting is shown as the page shows it: the router's choice first (its verdict, its
route's segmentation and auto's), then the other routes; both times are reported, as wall time
and as CPU time of all threads (what the update costs whatever else the machine runs).

    python benchmarks/app_latency.py --demo demo_out --size 480x640 --out app_latency.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def enlarged_split(data: Path, out: Path, size: tuple[int, int], count: int) -> Path:
    """The first ``count`` test frames of ``data`` resized to ``size`` (RGB bilinear, depth and
    labels nearest) as a dataset folder ``out`` (split ``test``)."""
    import cv2

    from geomprompt.data import RGBDDataset

    dataset = RGBDDataset(data, "test")
    h, w = size
    for sub in ("RGB", "Depth", "labels"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(min(count, len(dataset))):
        s = dataset.load(i)
        name = s["name"]
        rgb = cv2.resize(s["rgb"], (w, h), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(out / "RGB" / f"{name}.png"), rgb[..., ::-1])
        depth = cv2.resize(s["depth_u8"], (w, h), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(out / "Depth" / f"{name}.png"), depth)
        stored = (s["label"] + 1).clip(0, 255).astype("uint8")  # 255 (ignore) -> 0
        stored[s["label"] == 255] = 0
        cv2.imwrite(
            str(out / "labels" / f"{name}.png"),
            cv2.resize(stored, (w, h), interpolation=cv2.INTER_NEAREST),
        )
        lines.append(f"RGB/{name}.png\n")
    (out / "test.txt").write_text("".join(lines))
    (out / "classes.txt").write_text("".join(f"{c}\n" for c in dataset.classes))
    return out


def _median(values: list[float]) -> float:
    return round(statistics.median(values), 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demo", required=True, help="a finished `geomprompt demo` folder")
    p.add_argument("--segmenter", help="which of the demo's segmenters (default: the first)")
    p.add_argument("--size", default="480x640", help="frame size HxW (default: 480x640)")
    p.add_argument("--frames", type=int, default=4, help="frames timed (default: 4)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument("--precision", default="auto", help="auto (fp32 on a CPU), fp32 or bf16")
    p.add_argument("--out", help="also write the result as JSON here")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    import torch

    from geomprompt.app.config import AppConfig
    from geomprompt.app.explorer import Explorer
    from geomprompt.app.models import demo_sources, load_models
    from geomprompt.app.views import explore_view
    from geomprompt.utils import parse_hw

    if args.threads:
        torch.set_num_threads(args.threads)
    size = parse_hw(args.size)
    found = demo_sources(args.demo, args.segmenter)
    with tempfile.TemporaryDirectory() as tmp:
        data = enlarged_split(found.data, Path(tmp) / "data", size, args.frames + 1)
        cfg = AppConfig(
            segmenter=found.segmenter,
            segmenter_checkpoint=str(found.segmenter_checkpoint),
            prompt_checkpoint=str(found.prompt_checkpoint),
            recovery_checkpoint=str(found.recovery_checkpoint),
            router=str(found.router),
            data=str(data),
            device="cpu",
            precision=args.precision,
        )
        explorer = Explorer(load_models(cfg))
        cases: dict[str, list[float]] = {}
        stages: list[dict[str, float]] = []

        cpu: dict[str, list[float]] = {}

        def timed(case: str, fn: Any, start: tuple[float, float]) -> Any:
            """``fn()``; the wall and CPU (all threads) milliseconds since ``start``."""
            view = fn()
            cases.setdefault(case, []).append((time.perf_counter() - start[0]) * 1e3)
            cpu.setdefault(case, []).append((time.process_time() - start[1]) * 1e3)
            return view

        def update(case: str, i: int, corruption: str, severity: float) -> None:
            """One change as the page makes it: the router's choice, then every route."""
            args = ("test frame", i, None, None, corruption, severity)
            start = (time.perf_counter(), time.process_time())
            first = explore_view(explorer, *args, first=True)
            if first.summary["complete"]:  # computed before
                cases.setdefault(case, []).append((time.perf_counter() - start[0]) * 1e3)
                cpu.setdefault(case, []).append((time.process_time() - start[1]) * 1e3)
                return
            cases.setdefault(f"{case}: router's choice shown", []).append(
                (time.perf_counter() - start[0]) * 1e3
            )
            cpu.setdefault(f"{case}: router's choice shown", []).append(
                (time.process_time() - start[1]) * 1e3
            )
            whole = timed(f"{case}: all four routes shown", lambda: explore_view(explorer, *args),
                          start)  # fmt: skip
            if case == "setting change":
                stages.append({**first.summary["timings_ms"], **whole.summary["timings_ms"]})

        update("warm-up", args.frames, "noise", 0.5)  # a frame not timed
        cases.clear()
        cpu.clear()
        for i in range(args.frames):
            update("new frame", i, "hole", 0.9)
            for corruption, severity in (("hole", 0.5), ("noise", 0.9), ("missing", 1.0)):
                update("setting change", i, corruption, severity)
            update("same setting", i, "hole", 0.9)
    result = {
        "segmenter": found.segmenter,
        "size": list(size),
        "threads": torch.get_num_threads(),
        "precision": explorer.models.pipes["auto"].precision,
        "median_ms": {k: _median(v) for k, v in cases.items()},
        "median_cpu_ms (all threads)": {k: _median(v) for k, v in cpu.items()},
        "max_ms": {k: round(max(v), 1) for k, v in cases.items()},
        "updates": {k: len(v) for k, v in cases.items()},
        "stage_median_ms (setting change)": {
            k: _median([s.get(k, 0.0) for s in stages]) for k in stages[0]
        }
        if stages
        else {},
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
