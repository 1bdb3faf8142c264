"""Pieces of the demo's routing step (:func:`geomprompt.demo.run.run_demo` fits a router per
segmenter, then runs the mixed-failure stream on the demo's test split).

The router's validation stream runs on scenes the demo never trained or tested on: with
generated data, a second ``geomprompt synth`` at ``seed + 1`` (``OUT/data_val``, its test split);
with ``--data``, the images ``geomprompt train`` carved from the train split for validation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["stream_summary", "validation_scenes"]


def validation_scenes(out: Path, size: tuple[int, int], count: int, seed: int) -> tuple[str, str]:
    """Generate ``count`` validation scenes at ``seed + 1`` into ``out/data_val`` (reused when
    present with the same settings); returns ``(folder, the synth command)``."""
    import shlex

    from geomprompt.config import dump_yaml, to_flags, write_config
    from geomprompt.data.cli import SynthConfig
    from geomprompt.data.synth import generate_dataset

    folder = out / "data_val"
    h, w = size
    cfg = SynthConfig(out=str(folder), train=0, test=count, size=f"{h}x{w}", seed=seed + 1, jobs=2)
    done = folder / "config.yaml"
    if not (done.is_file() and done.read_text() == dump_yaml(cfg)):
        generate_dataset(folder, 0, count, size=(h, w), seed=seed + 1, workers=2)
        write_config(cfg, done)
    return str(folder), shlex.join(["geomprompt", "synth", *to_flags(cfg)])


def stream_summary(result: dict[str, Any]) -> dict[str, Any]:
    """What ``results.json`` keeps of a stream result."""
    keys = ("miou", "auto_minus_best_fixed", "gap_closed", "routing_confusion", "frames")
    out = {k: result[k] for k in keys}
    out["health_accuracy_3way"] = {k: v["accuracy_3way"] for k, v in result["health"].items()}
    if "latency" in result:
        out["health_cost"] = {k: v["ratio"] for k, v in result["latency"].items()}
    return out
