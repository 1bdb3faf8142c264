"""Pieces of the demo's routing step (:func:`geomprompt.demo.run.run_demo` fits a router per
segmenter, then runs the mixed-failure stream on the demo's test split).

The router's validation stream runs on scenes the demo never trained or tested on: with
generated data, a second ``geomprompt synth`` at ``seed + 1`` (``OUT/data_val``, its test split);
with ``--data``, the images ``geomprompt train`` carved from the train split for validation.
The alternatives table's last-good-depth hold runs on generated sequences (``OUT/sequences``,
``geomprompt synth --sequences`` at ``seed + 2``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["alternatives_summary", "sequence_scenes", "stream_summary", "validation_scenes"]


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


def sequence_scenes(out: Path, plan: Any, seed: int) -> str:
    """Generate the demo's sequences into ``out/sequences`` at ``seed + 2`` (reused when present
    with the same settings; no ROS bags); returns the ``geomprompt synth`` command."""
    import shlex

    from geomprompt.config import dump_yaml, to_flags, write_config
    from geomprompt.data.cli import SynthConfig
    from geomprompt.data.synth.sequences import generate_sequences, prepare_sequences_dir
    from geomprompt.demo.plan import SEQUENCES_FOLDER

    folder = out / SEQUENCES_FOLDER
    h, w = plan.size
    cfg = SynthConfig(
        out=str(folder), train=0, test=0, size=f"{h}x{w}", seed=seed + 2, jobs=2,
        sequences=plan.sequences, frames=plan.sequence_frames,
    )  # fmt: skip
    done = folder / "config.yaml"
    if not (done.is_file() and done.read_text() == dump_yaml(cfg)):
        prepare_sequences_dir(folder, force=True)
        generate_sequences(folder, cfg.sequence_options(), workers=cfg.jobs)
        write_config(cfg, done)
    return shlex.join(["geomprompt", "synth", *to_flags(cfg)])


def alternatives_summary(result: dict[str, Any]) -> dict[str, Any]:
    """What ``results.json`` keeps of an alternatives result: mIoU per row and condition, the
    costs, and the summary in words."""
    from geomprompt.evaluation.alternatives import alternatives_summary as in_words

    keep = ("miou", "extra_parameters", "extra_memory_mib", "extra_training")
    rows = {r["key"]: {k: r[k] for k in (*keep, "changes_deployed_model")} for r in result["rows"]}
    return {
        "conditions": list(result["conditions"]),
        "rows": rows,
        "router_chosen": result.get("router_chosen"),
        "summary": in_words(result),
    }
